"""The loop skeleton (train/skeleton.py) with a recording fake trainer: which steps run, which rows are written,
which steps are saved (cadence, end, time limit, deadline with room for the save), resume, a horizon set from
inside a step, one teardown when a step fails, and restore_or_init."""

import json
import time

import numpy as np
import optax
import pytest

from dynin_jax.train.skeleton import Cadence, Loop, restore_or_init


class Fake:
    """Records what the loop asked for; `row` gives {'x': step} where the cadence asks for one."""

    def __init__(self, save_sleep_s=0.0, fail_at=None, extra_rows_every=0):
        self.steps, self.saves, self.ticks, self.closed = [], [], [], []
        self.save_sleep_s, self.fail_at, self.extra_rows_every = save_sleep_s, fail_at, extra_rows_every

    def step(self, i):
        if i == self.fail_at:
            raise RuntimeError(f"step {i} failed")
        self.steps.append(i)

    def row(self, tick):
        self.ticks.append(tick)
        if tick.log:
            return {"x": tick.step, "dt": tick.step_time_s()}
        if self.extra_rows_every and tick.step % self.extra_rows_every == 0:
            return {"extra": tick.step}
        return None

    def save(self, step):
        time.sleep(self.save_sleep_s)
        self.saves.append(step)

    def run(self, loop):
        return loop.run(self.step, self.row, self.save, close=(lambda: self.closed.append(True),))


def rows(workdir):
    return [json.loads(line) for line in open(workdir / "metrics.jsonl")]


def test_rows_and_checkpoints_follow_the_cadence(tmp_path):
    fake = Fake()
    last = fake.run(Loop(str(tmp_path), Cadence(max_steps=7, log_every=3, save_every=5), tensorboard=False))
    assert fake.steps == list(range(7))
    assert [r["step"] for r in rows(tmp_path)] == [3, 6, 7] and [r["x"] for r in rows(tmp_path)] == [3, 6, 7]
    assert fake.saves == [5, 7] and fake.closed == [True]
    assert last["step"] == 7 and last["x"] == 7 and "time" in last
    assert [t.done for t in fake.ticks] == [False] * 6 + [True]
    assert all(r["dt"] >= 0 for r in rows(tmp_path))


def test_a_trainer_may_add_rows_between_log_steps(tmp_path):
    fake = Fake(extra_rows_every=2)
    fake.run(Loop(str(tmp_path), Cadence(max_steps=6, log_every=3, save_every=100), tensorboard=False))
    assert [(r["step"], "x" in r) for r in rows(tmp_path)] == [(2, False), (3, True), (4, False), (6, True)]


def test_resume_starts_at_the_restored_step(tmp_path):
    fake = Fake()
    fake.run(Loop(str(tmp_path), Cadence(max_steps=6, log_every=2, save_every=2), start=4, tensorboard=False))
    assert fake.steps == [4, 5] and fake.saves == [6] and [r["step"] for r in rows(tmp_path)] == [6]
    done = Fake()
    assert done.run(Loop(str(tmp_path), Cadence(6, 2, 2), start=6, tensorboard=False)) == {}
    assert done.steps == [] and done.saves == [] and done.closed == [True]


@pytest.mark.parametrize("log_on_stop,expected_rows", [(False, []), (True, [1])])
def test_time_limit_saves_and_stops(tmp_path, log_on_stop, expected_rows):
    fake = Fake()
    fake.run(Loop(str(tmp_path), Cadence(100, log_every=10, save_every=50, time_limit_s=1e-9, log_on_stop=log_on_stop),
                  tensorboard=False))
    assert fake.steps == [0] and fake.saves == [1]  # saved although save_every=50
    assert [r["step"] for r in rows(tmp_path)] == expected_rows and fake.ticks[0].done


def test_deadline_leaves_room_for_the_longest_save(tmp_path):
    # every step saves (0.5 s); the deadline is 0.8 s away: at step 2 (about 0.5 s in) the next save would end past
    # it, so the loop stops there; without the room it would run a third step
    fake = Fake(save_sleep_s=0.5)
    fake.run(Loop(str(tmp_path), Cadence(100, 100, save_every=1, deadline_unix=time.time() + 0.8), tensorboard=False))
    assert fake.saves == [1, 2] and fake.steps == [0, 1]


def test_a_horizon_set_inside_a_step_ends_the_run_there(tmp_path):
    fake = Fake()
    loop = Loop(str(tmp_path), Cadence(max_steps=1000, log_every=100, save_every=100), tensorboard=False)

    def step(i):
        fake.step(i)
        if i == 1:
            loop.set_horizon(6, 4)
    loop.run(step, fake.row, fake.save)
    assert fake.steps == list(range(6)) and fake.saves == [4, 6] and [r["step"] for r in rows(tmp_path)] == [6]


def test_a_failing_step_still_tears_down_once(tmp_path):
    fake = Fake(fail_at=3)
    loop = Loop(str(tmp_path), Cadence(10, log_every=1, save_every=2), tensorboard=False)
    with pytest.raises(RuntimeError, match="step 3 failed"):
        fake.run(loop)
    assert fake.closed == [True] and fake.saves == [2] and [r["step"] for r in rows(tmp_path)] == [1, 2, 3]
    assert fake.run(Loop(str(tmp_path), Cadence(10, 1, 2), start=10, tensorboard=False)) == {}  # the file reopens


class FakeCheckpointer:
    directory = "/ckpt"

    def __init__(self, latest):
        self.latest, self.restored = latest, []

    def latest_step(self):
        return self.latest

    def restore(self, step, abstract_params, abstract_opt_state):
        self.restored.append((step, abstract_params, abstract_opt_state))
        return {"w": np.full(3, 7.0, np.float32)}, "opt", {"step": step}


def test_restore_or_init():
    tx = optax.sgd(0.1, momentum=0.9)
    fresh = FakeCheckpointer(None)
    params, opt_state, start = restore_or_init(fresh, tx, lambda: {"w": np.zeros(3, np.float32)},
                                               lambda: pytest.fail("no checkpoint: nothing to restore"), "fake")
    assert start == 0 and not fresh.restored and np.array_equal(params["w"], np.zeros(3))
    assert np.array_equal(opt_state[0].trace["w"], np.zeros(3))
    found = FakeCheckpointer(12)
    params, opt_state, start = restore_or_init(found, tx, lambda: pytest.fail("a checkpoint: no init"),
                                               lambda: {"w": np.zeros(3, np.float32)}, "fake")
    assert start == 12 and opt_state == "opt" and params["w"][0] == 7.0
    (step, abstract, abstract_opt), = found.restored
    assert step == 12 and abstract_opt[0].trace["w"].shape == (3,)  # the optimizer state's shapes, not values
