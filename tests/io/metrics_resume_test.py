"""metrics.jsonl after a resume that replays steps: readers (read_metrics, the recipe report) see one
row per step, the replay's; a row cut by a kill is not glued onto the next run's first row."""

import json
import os

from dynin_jax.io.metrics import MetricsWriter, read_metrics
from dynin_jax.recipes import report


def test_resume_replay_leaves_one_metrics_row_per_step(tmp_path):
    """A run logs steps 1..6 and is killed mid-row; the resume from the step-4 checkpoint logs 5..8."""
    work = str(tmp_path)
    w = MetricsWriter(work, tensorboard=False)
    for s in range(1, 7):
        w.write(s, {"loss": 10.0 + s})
    w.close()
    with open(os.path.join(work, "metrics.jsonl"), "a") as f:
        f.write('{"step": 7, "lo')  # the kill
    w = MetricsWriter(work, tensorboard=False)
    for s in range(5, 9):
        w.write(s, {"loss": float(s)})
    w.close()
    lines = open(os.path.join(work, "metrics.jsonl")).read().splitlines()
    assert lines[6] == '{"step": 7, "lo' and json.loads(lines[7])["step"] == 5  # the cut row stays on its line
    want = [(s, 10.0 + s) for s in range(1, 5)] + [(s, float(s)) for s in range(5, 9)]
    for rows in (read_metrics(os.path.join(work, "metrics.jsonl")),
                 report.read_metrics(os.path.join(work, "metrics.jsonl"))):
        assert [(r["step"], r["loss"]) for r in rows] == want
