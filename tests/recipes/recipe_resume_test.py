"""Resumable stages of the LIBERO recipe: markers, skip on rerun, corrupt markers/outputs rerun, input
conflicts, --restart cascade, time limits; the collect stage for real (shards, statistics, pipeline.json)
with a fake expert so no simulator runs."""

import json
import os

import numpy as np
import pytest

from dynin_jax.recipes import stages as st
from dynin_jax.recipes.libero import INCOMPLETE, STAGES, Recipe, load_config, main

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
CFG = os.path.join(ROOT, "configs", "libero_small.py")


# ---- Unit mechanics -------------------------------------------------------------------------------
def test_unit_marker_lifecycle(tmp_path):
    root = str(tmp_path)
    u = st.Unit(root, "a")
    inputs = {"x": 1}
    assert u.status(inputs) == "fresh"
    u.begin(inputs)
    assert u.status(inputs) == "resume"  # started, not finished
    out = tmp_path / "a" / "out.bin"
    out.write_bytes(b"12345")
    u.finish(inputs, [str(out)], {"n": 5, "wall_s": 1.0})
    assert u.status(inputs) == "done"
    assert u.marker()["outputs"] == {"a/out.bin": 5}
    out.write_bytes(b"123")  # truncated output
    assert u.problems(inputs) == ["a/out.bin has 3 bytes, expected 5"]
    assert u.status(inputs) == "resume"
    out.write_bytes(b"12345")
    (tmp_path / "a" / st.DONE).write_text('{"inputs_digest": ')  # corrupt marker
    assert u.marker() is None and u.status(inputs) == "resume"
    with pytest.raises(st.InputsConflict, match="x"):
        u.status({"x": 2})


def test_digest_ignores_wall_clock_fields(tmp_path):
    u = st.Unit(str(tmp_path), "b")
    a = u.finish({}, [], {"n": 1, "wall_s": 1.0})["digest"]
    b = u.finish({}, [], {"n": 1, "wall_s": 9.0})["digest"]
    assert a == b != u.finish({}, [], {"n": 2, "wall_s": 1.0})["digest"]
    assert st.diff_keys({"a": {"b": 1, "c": 2}}, {"a": {"b": 1, "c": 3}, "d": 0}) == ["a.c", "d"]


# ---- the driver with stub stages --------------------------------------------------------------------
class StubRecipe(Recipe):
    """Every stage writes one file; `fail_in` makes a stage report itself incomplete once."""

    calls: list

    def __init__(self, *a, fail_in=(), **kw):
        super().__init__(*a, **kw)
        self.calls, self.fail_in = [], set(fail_in)

    def _stage(self, name):
        self.calls.append(name)
        if name in self.fail_in:
            self.fail_in.discard(name)
            return False, {}, []
        p = os.path.join(self.root, name, "out.txt")
        with open(p, "w") as f:
            f.write(name * 3)
        return True, {"stage": name}, [p]

    def stage_collect(self):
        return self._stage("collect")

    def stage_tokenizer(self):
        return self._stage("tokenizer")

    def stage_train(self):
        return self._stage("train")

    def stage_evaluate(self):
        return self._stage("evaluate")

    def stage_report(self):
        return self._stage("report")


def _tiny():
    return load_config(CFG + ":tiny")


def test_second_invocation_skips_and_corruption_reruns(tmp_path):
    cfg = _tiny()
    r = StubRecipe(cfg, str(tmp_path))
    assert r.run() == {s: "ran" for s in STAGES} and r.calls == list(STAGES)
    r2 = StubRecipe(cfg, str(tmp_path))
    assert r2.run() == {s: "skipped" for s in STAGES} and r2.calls == []
    # corrupt one stage's marker and truncate another's output: exactly those rerun
    (tmp_path / "tokenizer" / st.DONE).write_text("not json")
    (tmp_path / "evaluate" / "out.txt").write_text("e")
    r3 = StubRecipe(cfg, str(tmp_path))
    status = r3.run()
    # the rerun outputs equal the old ones, so their digests (and what depends on them) stay valid
    assert r3.calls == ["tokenizer", "evaluate"]
    assert status["tokenizer"] == status["evaluate"] == "ran" and status["train"] == status["report"] == "skipped"


def test_crashed_stage_resumes_and_blocks_later_stages(tmp_path):
    cfg = _tiny()
    r = StubRecipe(cfg, str(tmp_path), fail_in={"train"})
    status = r.run()
    assert status["train"] == "incomplete" and status["evaluate"] == "blocked" and status["report"] == "ran"
    assert os.path.exists(tmp_path / "train" / st.INPUTS) and not os.path.exists(tmp_path / "train" / st.DONE)
    r2 = StubRecipe(cfg, str(tmp_path))
    assert r2.run()["train"] == "ran" and r2.calls == ["train", "evaluate", "report"]
    # a later stage alone, before its inputs exist, is blocked rather than run on nothing
    r3 = StubRecipe(cfg, str(tmp_path / "other"))
    assert r3.run(stages=["train"]) == {"train": "blocked"} and r3.calls == []


def test_changed_inputs_conflict_until_restart(tmp_path):
    cfg = _tiny()
    StubRecipe(cfg, str(tmp_path)).run()
    cfg2 = json.loads(json.dumps(cfg))
    cfg2["train"]["optim"]["peak_lr"] = 1e-4
    with pytest.raises(st.InputsConflict, match="train.optim.peak_lr"):
        StubRecipe(cfg2, str(tmp_path)).run()
    r = StubRecipe(cfg2, str(tmp_path))
    status = r.run(restart=["train"])  # cascades to evaluate and report
    assert r.calls == ["train", "evaluate", "report"] and status["collect"] == "skipped"
    # additive change: more rollout settings keep the evaluate stage's finished units
    cfg3 = load_config(CFG + ":tiny,ablation=tau_sweep")
    cfg3["train"] = cfg2["train"]
    r = StubRecipe(cfg3, str(tmp_path))
    r.run()
    assert r.calls == ["evaluate", "report"]


def test_time_limit_leaves_stages_incomplete(tmp_path):
    r = StubRecipe(_tiny(), str(tmp_path), time_limit_s=1e-9)
    status = r.run()
    assert status["collect"] == "incomplete" and r.calls == []
    assert all(status[s] == "blocked" for s in ("tokenizer", "train", "evaluate"))


def test_unknown_stage_is_an_error(tmp_path):
    with pytest.raises(ValueError, match="unknown stage"):
        StubRecipe(_tiny(), str(tmp_path)).run(stages=["colect"])


# ---- collect for real, with a fake expert --------------------------------------------------------
def _fake_collect_task(task_name, episodes, *, num_envs, image_size, backend="c", impl="jax", only_success=False,
                       progress=None, renderer="auto", init="fixed"):
    from dynin_jax.envs.mjx_libero.collect import Demo
    suite, name = task_name.split("/")
    rng = np.random.default_rng(len(name))
    for i in range(episodes):
        T = 8 + i
        a = rng.uniform(-1, 1, (T, 7)).astype(np.float32)
        a[:, 6] = np.sign(a[:, 6])
        imgs = rng.integers(0, 255, (T + 1, image_size, image_size, 3), dtype=np.uint8)
        yield Demo(suite, name, name.replace("_", " "), i, i != 1, imgs, imgs, a,
                   np.zeros((T + 1, 8), np.float32), np.zeros((T + 1, 7), np.float32), index=i)


def test_collect_stage_writes_source_and_resumes(tmp_path, monkeypatch):
    import dynin_jax.envs.mjx_libero.collect as collect_mod
    from dynin_jax.data.mcap_shards import ShardReader
    from dynin_jax.data.stats import load_stats
    monkeypatch.setattr(collect_mod, "collect_task", _fake_collect_task)
    cfg = _tiny()
    cfg["collect"].update(episodes_per_task=4, heldout_per_task=1, tasks="0,1", image_size=16)
    root = str(tmp_path)
    assert Recipe(cfg, root).run(stages=["collect"]) == {"collect": "ran"}
    src = tmp_path / "shards" / "mjx_libero"
    links = sorted(p for p in os.listdir(src) if p.endswith(".mcap"))
    assert len(links) == 2 and all(os.path.islink(src / p) for p in links)
    with ShardReader(str(src / links[0])) as sh:
        assert len(sh.episodes) == 2  # init 0 and 2 (init 1 failed; init 3 is held out)
    held = Recipe(cfg, root).heldout_paths()
    assert len(held) == 2
    with ShardReader(held[0]) as sh:
        assert len(sh.episodes) == 1
    stats = load_stats(str(src))
    assert stats.dim == 7
    pipe = json.loads((tmp_path / "shards" / "pipeline.json").read_text())
    assert pipe["mixture"] == {"mjx_libero": 1.0} and pipe["cameras"] == ["primary"]
    summary = st.Unit(root, "collect").marker()["summary"]
    assert summary["per_suite"]["libero_spatial"] == {"attempted": 8, "success": 6, "train": 4, "heldout": 2}
    # second invocation: nothing simulated
    calls = []
    monkeypatch.setattr(collect_mod, "collect_task", lambda *a, **k: calls.append(a) or _fake_collect_task(*a, **k))
    assert Recipe(cfg, root).run(stages=["collect"]) == {"collect": "skipped"} and calls == []
    # a truncated shard: only its task is collected again, and the stage's outputs agree afterwards
    target = os.path.realpath(src / links[1])
    with open(target, "r+b") as f:
        f.truncate(100)
    assert Recipe(cfg, root).run(stages=["collect"]) == {"collect": "ran"} and len(calls) == 1
    with ShardReader(str(src / links[1])) as sh:
        assert len(sh.episodes) == 2
    assert not st.Unit(root, "collect").problems(Recipe(cfg, root).inputs("collect"))


def test_cli_exit_status_reports_incomplete(tmp_path, monkeypatch):
    import dynin_jax.envs.mjx_libero.collect as collect_mod
    monkeypatch.setattr(collect_mod, "collect_task", _fake_collect_task)
    rc = main(["--config", CFG + ":tiny", "--workdir", str(tmp_path), "--stages", "collect",
               "--set", "collect.image_size=16"])
    assert rc == 0
    rc = main(["--config", CFG + ":tiny", "--workdir", str(tmp_path), "--stages", "collect,tokenizer",
               "--set", "collect.image_size=16", "--time-limit-s", "1e-9"])
    assert rc == INCOMPLETE
    row = json.loads((tmp_path / "invocations.jsonl").read_text().strip().splitlines()[-1])
    assert row["status"] == {"collect": "skipped", "tokenizer": "incomplete"}
