"""Per-slot refill: a slot whose episode ended starts the task's next initial state at the next chunk boundary.
Every episode's outcome (success, steps) and video is the same as when one lane holds all of a task's episodes
at once (deterministic policies), on fakes (remote policy, threads and processes, perturbations, per-env
instructions, the random agent) and on the C backend (scripted expert); utilisation is reported."""

import os
import warnings

import numpy as np
import pytest

from dynin_jax.eval import EvalConfig, run_evaluation
from dynin_jax.eval.fakes import FakeEnv, FakeEnvFactory, FakePolicy, good, need


def cfg(out, **kw):
    d = dict(out=str(out), policy="checkpoint", suites=("spatial", "object"), tasks=(0, 1), episodes=9,
             progress=False)
    d.update(kw)
    return EvalConfig(**d)


def episodes(summary_out):
    """{task key: [(init_id, success, steps)]} from the per-task JSON files."""
    import json
    d = os.path.join(summary_out, "tasks")
    return {f[:-5]: [(e["init_id"], e["success"], e["steps"]) for e in json.load(open(os.path.join(d, f)))["episodes"]]
            for f in sorted(os.listdir(d))}


ALL_AT_ONCE = dict(num_envs=18, envs_per_task=9, groups=1, workers=1)


@pytest.mark.parametrize("layout", [dict(num_envs=4, envs_per_task=2, groups=2, workers=2, execute_steps=2),
                                    dict(num_envs=3, envs_per_task=3, groups=1, workers=1),
                                    dict(num_envs=4, envs_per_task=2, groups=2, workers=1, worker_kind="process")])
def test_refill_matches_all_at_once(tmp_path, layout):
    kw = dict(execute_steps=layout.get("execute_steps"))
    ref = run_evaluation(cfg(tmp_path / "ref", **ALL_AT_ONCE, **kw), env_factory=FakeEnvFactory(max_steps=12),
                         policy=FakePolicy(horizon=3))
    s = run_evaluation(cfg(tmp_path / "refill", **layout), env_factory=FakeEnvFactory(max_steps=12),
                       policy=FakePolicy(horizon=3))
    want = episodes(ref["config"]["out"])
    assert episodes(s["config"]["out"]) == want
    for key, eps in want.items():                      # and both are the fake's rule
        suite, k = key.split("__")
        assert eps == [(i, good(suite, int(k), i), need(i) if good(suite, int(k), i) else 12) for i in range(9)]
    assert ref["env_utilisation"] == pytest.approx(ref["live_env_steps"] / ref["env_steps"])
    assert s["live_env_steps"] == ref["live_env_steps"]
    assert s["env_utilisation"] > 0.6 > ref["env_utilisation"]     # one wave of 9 runs to 12 steps: ~55 %


def test_refill_with_perturbation_and_videos(tmp_path):
    import imageio.v2 as imageio
    kw = dict(suites=("spatial",), perturb="camera=1", clean=True, videos=2)
    ref = run_evaluation(cfg(tmp_path / "ref", num_envs=9, envs_per_task=9, groups=1, **kw),
                         env_factory=FakeEnvFactory(max_steps=9), policy=FakePolicy(horizon=2))
    s = run_evaluation(cfg(tmp_path / "refill", num_envs=4, envs_per_task=2, groups=2, workers=2, **kw),
                       env_factory=FakeEnvFactory(max_steps=9), policy=FakePolicy(horizon=2))
    assert episodes(s["config"]["out"]) == episodes(ref["config"]["out"])
    assert [r["videos"] for r in s["per_task"]] == [r["videos"] for r in ref["per_task"]]
    for r in s["per_task"]:
        assert len(r["videos"]) == 4
        for v in r["videos"]:                     # frames of the episode from reset to its last step, as one wave
            with warnings.catch_warnings():
                warnings.filterwarnings("ignore", message="os.fork")
                a = np.stack(imageio.mimread(os.path.join(s["config"]["out"], v)))
                b = np.stack(imageio.mimread(os.path.join(ref["config"]["out"], v)))
            assert a.shape == b.shape and np.abs(a.astype(int) - b).max() <= 8
            i = int(os.path.basename(v)[2:4])
            assert abs(int(a[0, 2, 2, 0]) - (8 * i) % 256) <= 8             # the first frame is episode i's reset
    written = sorted(f for _, _, fs in os.walk(os.path.join(s["config"]["out"], "videos")) for f in fs)
    assert len(written) == sum(len(r["videos"]) for r in s["per_task"])     # tentative mp4s were pruned


class InstructionEnv(FakeEnv):
    """Per-env instructions drawn at reset (like language perturbations): episodes i % 4 == 1 get an
    instruction the fake policy gives up on, so they fail unless the refilled slot's instruction is fresh."""

    def instructions(self, state):
        return [f"{self.instruction} [indirect]" if i % 4 == 1 else self.instruction for i in state.init_id]


class InstructionFactory(FakeEnvFactory):
    def __call__(self, task_name, num_envs, **kw):
        return InstructionEnv(task_name, num_envs, max_steps=self.max_steps, **kw)


def test_refilled_slots_get_their_own_instructions(tmp_path):
    ref = run_evaluation(cfg(tmp_path / "ref", **ALL_AT_ONCE), env_factory=InstructionFactory(max_steps=12),
                         policy=FakePolicy(horizon=3))
    s = run_evaluation(cfg(tmp_path / "refill", num_envs=4, envs_per_task=2, groups=2, workers=2),
                       env_factory=InstructionFactory(max_steps=12), policy=FakePolicy(horizon=3))
    want = episodes(ref["config"]["out"])
    assert episodes(s["config"]["out"]) == want
    for key, eps in want.items():
        suite, k = key.split("__")
        ok = [good(suite, int(k), i) and i % 4 != 1 for i in range(9)]
        assert [e[1] for e in eps] == ok


def test_random_agent_is_layout_independent(tmp_path):
    kw = dict(policy="random", tasks=(0,))
    a = run_evaluation(cfg(tmp_path / "a", num_envs=9, envs_per_task=9, **kw), env_factory=FakeEnvFactory(max_steps=12))
    b = run_evaluation(cfg(tmp_path / "b", num_envs=4, envs_per_task=2, workers=2, **kw),
                       env_factory=FakeEnvFactory(max_steps=12))
    assert episodes(a["config"]["out"]) == episodes(b["config"]["out"])


def test_expert_on_the_c_backend_matches_all_at_once(tmp_path):
    """Real physics: 3 episodes of spatial/0 in 2 slots (the first to end is refilled with episode 2) against
    one lane of 3; the expert's per-env state is reset with the slot."""
    kw = dict(policy="expert", suites=("spatial",), tasks=(0,), episodes=3, groups=1, workers=1)
    ref = run_evaluation(cfg(tmp_path / "ref", num_envs=3, envs_per_task=3, **kw))
    s = run_evaluation(cfg(tmp_path / "refill", num_envs=2, envs_per_task=2, **kw))
    want = episodes(ref["config"]["out"])
    assert episodes(s["config"]["out"]) == want
    assert [ok for _, ok, _ in want["libero_spatial__0"]] == [True] * 3
    assert s["live_env_steps"] == ref["live_env_steps"] == sum(st for _, _, st in want["libero_spatial__0"])


def test_idle_lanes_are_queried_with_live_text(tmp_path):
    """A lane whose task ended while another lane of its group runs on stays in the group's batch; the policy
    (which, like Policy.act, rejects empty instructions) sees only real instructions, and every episode's outcome
    equals a one-lane evaluation."""
    kw = dict(suites=("spatial",), tasks=(0, 1, 2, 3), episodes=1)
    seen = []

    class Recording(FakePolicy):
        def act(self, images, instructions):
            seen.append(list(instructions))
            return super().act(images, instructions)

    ref = run_evaluation(cfg(tmp_path / "ref", num_envs=1, envs_per_task=1, groups=1, workers=1, **kw),
                         env_factory=FakeEnvFactory(max_steps=12), policy=FakePolicy(horizon=3))
    s = run_evaluation(cfg(tmp_path / "idle", num_envs=4, envs_per_task=1, groups=1, workers=2, **kw),
                       env_factory=FakeEnvFactory(max_steps=12), policy=Recording(horizon=3))
    assert episodes(s["config"]["out"]) == episodes(ref["config"]["out"])
    steps = sorted(e[0][2] for e in episodes(ref["config"]["out"]).values())
    assert steps[0] < steps[-1]                                   # lanes do go idle before the last one ends
    assert all(len(q) == 4 and all(q) for q in seen)
    assert any(len(set(q)) < 4 for q in seen)                     # the idle rows carry a live lane's text
