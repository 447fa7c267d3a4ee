"""Perturbation families and instruction tracks become conditions with their own task files, a robustness
section (per family + average) and an ID/OOD section (ID = direct, OOD = mean(commonsense, indirect))."""

import pytest

from dynin_jax.eval import EvalConfig, run_evaluation
from dynin_jax.eval.fakes import FakeEnvFactory, FakePolicy


def cfg(tmp_path, **kw):
    d = dict(out=str(tmp_path / "o"), policy="checkpoint", suites=("spatial",), tasks=(0, 1), episodes=6,
             num_envs=6, envs_per_task=6, groups=1, progress=False)
    d.update(kw)
    return EvalConfig(**d)


def clean_success(k):          # fake rule: episode i of spatial task k is good iff (i + 2k) % 3 != 0
    return sum((i + 2 * k) % 3 != 0 for i in range(6)) / 6


def perturbed_success(k):      # ... and, under a perturbation, i is odd
    return sum((i + 2 * k) % 3 != 0 and i % 2 == 1 for i in range(6)) / 6


def test_robustness_per_family(tmp_path):
    s = run_evaluation(cfg(tmp_path, perturb="camera=2,light=1", clean=True), env_factory=FakeEnvFactory(),
                       policy=FakePolicy())
    assert list(s["conditions"]) == ["clean", "camera=2", "light=1"]
    clean = (clean_success(0) + clean_success(1)) / 2
    pert = (perturbed_success(0) + perturbed_success(1)) / 2
    assert s["macro_average"] == pytest.approx(clean)
    assert s["robustness"] == pytest.approx({"camera=2": pert, "light=1": pert, "average": pert, "clean": clean})
    assert sorted(r["condition"] for r in s["per_task"]) == ["camera=2"] * 2 + ["clean"] * 2 + ["light=1"] * 2
    import os
    files = sorted(os.listdir(tmp_path / "o" / "tasks"))
    assert files == ["libero_spatial__0.json", "libero_spatial__0__camera-2.json", "libero_spatial__0__light-1.json",
                     "libero_spatial__1.json", "libero_spatial__1__camera-2.json", "libero_spatial__1__light-1.json"]
    md = (tmp_path / "o" / "results.md").read_text()
    assert "## Robustness" in md and f"| average | {100 * pert:.1f} |" in md


def test_combined_perturbation_is_one_condition(tmp_path):
    s = run_evaluation(cfg(tmp_path, perturb="camera=2,light=1", perturb_mode="combined"),
                       env_factory=FakeEnvFactory(), policy=FakePolicy())
    assert list(s["conditions"]) == ["camera=2,light=1"]
    assert s["robustness"]["camera=2,light=1"] == pytest.approx((perturbed_success(0) + perturbed_success(1)) / 2)


def test_instruction_tracks_id_ood_gap(tmp_path):
    s = run_evaluation(cfg(tmp_path, instructions=("direct", "commonsense", "indirect")),
                       env_factory=FakeEnvFactory(), policy=FakePolicy())
    clean = (clean_success(0) + clean_success(1)) / 2
    tr = s["instruction_tracks"]
    assert tr["tracks"] == pytest.approx({"direct": clean, "commonsense": clean, "indirect": 0.0})
    assert tr["ID"] == pytest.approx(clean) and tr["OOD"] == pytest.approx(clean / 2)
    assert tr["gap"] == pytest.approx(clean / 2)
    assert {r["instruction"] for r in s["per_task"] if r["condition"] == "track=indirect"} == \
           {"fake task 0 of libero_spatial [indirect]", "fake task 1 of libero_spatial [indirect]"}
    assert "gap (ID - OOD, pp)" in (tmp_path / "o" / "results.md").read_text()
