"""The runner's layout and overlap: lanes of one group spread over workers, workers that hold several lanes
hold lanes of different groups, and env steps of one group run while the policy answers another."""

import threading
import time

from dynin_jax.eval import EvalConfig, run_evaluation
from dynin_jax.eval.fakes import FakeEnv, FakeEnvFactory, FakePolicy
from dynin_jax.eval.runner import layout


def test_layout_spreads_groups_over_workers():
    lanes, g, w = layout(10, 2, 14)
    assert (g, w) == (2, 10) and sorted(k for _, k in lanes) == list(range(10))     # one lane per worker
    lanes, g, w = layout(10, 2, 5)
    for k in range(5):
        assert sorted(grp for grp, kk in lanes if kk == k) == [0, 1]                  # one lane of each group
    lanes, g, w = layout(3, 4, 1)
    assert g == 3 and [grp for grp, _ in lanes] == [0, 1, 2] and {k for _, k in lanes} == {0}


class Timeline:
    def __init__(self):
        self.lock, self.events = threading.Lock(), []

    def add(self, kind, t0, t1):
        with self.lock:
            self.events.append((kind, t0, t1))


class TimedEnv(FakeEnv):
    def step(self, state, actions, render=True):
        t0 = time.perf_counter()
        out = super().step(state, actions, render)
        time.sleep(0.004)
        TL.add("env", t0, time.perf_counter())
        return out


class TimedFactory(FakeEnvFactory):
    def __call__(self, task_name, num_envs, **kw):
        return TimedEnv(task_name, num_envs, max_steps=self.max_steps, **kw)


class TimedPolicy(FakePolicy):
    def act(self, images, instructions):
        t0 = time.perf_counter()
        time.sleep(0.01)
        out = super().act(images, instructions)
        TL.add("policy", t0, time.perf_counter())
        return out


TL = Timeline()


def test_env_steps_overlap_policy_queries(tmp_path):
    cfg = EvalConfig(out=str(tmp_path / "o"), policy="checkpoint", suites=("spatial",), tasks=(0, 1), episodes=4,
                     num_envs=4, envs_per_task=2, groups=2, workers=2, progress=False)
    s = run_evaluation(cfg, env_factory=TimedFactory(max_steps=12), policy=TimedPolicy(horizon=3))
    env = [(a, b) for k, a, b in TL.events if k == "env"]
    pol = [(a, b) for k, a, b in TL.events if k == "policy"]
    overlapped = sum(1 for a, b in env if any(a < pb and pa < b for pa, pb in pol))
    assert overlapped >= len(env) // 4, (overlapped, len(env))
    assert s["timing"]["policy_queries"] == len(pol)
