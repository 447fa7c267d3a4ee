"""recipes/remask_report: PPO curves from a run's metrics and the schedule table from evaluate.py outputs."""

import json
import os

import pytest

from dynin_jax.recipes.remask_report import main


def test_report_reads_the_run_and_the_evaluations(tmp_path):
    rl = tmp_path / "rl"
    rl.mkdir()
    with open(rl / "metrics.jsonl", "w") as f:
        for s in range(1, 6):
            f.write(json.dumps({"step": s, "return": -0.1 * (6 - s), "success": 0.1 * s, "evals_per_chunk": 12.0 - s,
                                "approx_kl": 0.01, "clip_frac": 0.1, "remask_count": 2.5}) + "\n")
    evals = []
    for name, ok, ev in (("bl7", 0.58, 12.2), ("controller", 0.6, 7.5)):
        d = tmp_path / name
        d.mkdir()
        (d / "results.json").write_text(json.dumps({"macro_average": ok, "episodes": 500, "per_suite": {},
                                                    "latency": {"evals_per_chunk": {"mean": ev},
                                                                "query_ms": {"mean": 30.0}}}))
        evals.append(f"{name}={d}")
    assert main(["--rl", str(rl), "--evals", *evals, "--out", str(tmp_path / "docs")]) == 0
    md = (tmp_path / "docs" / "remask.md").read_text()
    assert "5 iterations; last: shaped return -0.100, success 0.500, evaluations per chunk 7.000" in md
    assert "| bl7 | 58.0% | 500 | 12.20 | 30.0 |" in md and "| controller | 60.0% | 500 | 7.50 | 30.0 |" in md
    assert os.path.getsize(tmp_path / "docs" / "remask_curves.png") > 1000


def test_bad_directories_are_one_line_errors(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        main(["--rl", str(tmp_path), "--out", str(tmp_path / "o")])
    assert e.value.code == 2 and "no metrics.jsonl there" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--rl", str(tmp_path), "--evals", f"x={tmp_path}", "--out", str(tmp_path / "o")])
    assert "results.json does not exist" in capsys.readouterr().err
