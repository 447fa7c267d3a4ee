"""The one training-loop skeleton the policy (train/loop.py), tokenizer (train/tokenizer/trainer.py) and PPO
(rl/train.py) trainers run on: steps from the resumed step to `max_steps`, metrics rows, checkpoints, a time
budget, a progress bar, one teardown.

A trainer keeps its own state and hands the loop three functions:
  step(i)     one step (update, iteration) from i completed steps to i + 1
  row(tick)   the metrics row of completed step `tick.step`, or None for none; called after every step, with
              `tick.log` set where the cadence asks for a row (every log_every, at max_steps and, with
              `log_on_stop`, at the step a time limit stops at); a trainer may add rows of its own (held-out evals)
  save(step)  a checkpoint of completed step `step`: every save_every, at max_steps, and when out of time
Rows go to `workdir/metrics.jsonl` (io.metrics.MetricsWriter, TensorBoard too when asked); once over the time
limit or at the deadline the loop saves and stops, and the next invocation resumes from that checkpoint.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from typing import Any, Callable, Iterable

import jax
from tqdm import tqdm

from dynin_jax.io.metrics import MetricsWriter

log = logging.getLogger("dynin_jax.train")


@dataclasses.dataclass(frozen=True)
class Cadence:
    max_steps: int
    log_every: int
    save_every: int
    time_limit_s: float = 0.0   # > 0: stop (after a save) once this invocation's loop has run this long
    deadline_unix: float = 0.0  # > 0: stop (after a save) when time.time() + the longest save so far reaches it
    log_on_stop: bool = False   # a row also at the step a time limit stops at


@dataclasses.dataclass(frozen=True)
class Tick:
    """Where the loop is after a step, handed to `row`."""

    step: int     # completed steps
    log: bool     # the cadence asks for a row here
    done: bool    # the last step of this invocation (max_steps reached or out of time)
    window_start: float  # time.perf_counter() at the last written row (or the loop's start)
    window_steps: int    # steps since then, this one included
    loop_start: float

    def step_time_s(self) -> float:
        """Mean wall seconds per step since the last row, measured now: call it once the metrics are on the
        host (steps dispatch asynchronously)."""
        return (time.perf_counter() - self.window_start) / self.window_steps

    def elapsed_s(self) -> float:
        return time.perf_counter() - self.loop_start


@dataclasses.dataclass(frozen=True)
class Progress:
    """A tqdm bar: `postfix(row)` picks what the bar shows of each written row."""

    desc: str
    unit: str = "step"
    postfix: Callable[[dict[str, Any]], dict[str, str]] = lambda row: {}


class Loop:
    """Runs steps `start`..`cadence.max_steps` of one trainer: `Loop(...).run(step, row, save)`."""

    def __init__(self, workdir: str, cadence: Cadence, *, start: int = 0, tensorboard: bool = True,
                 progress: Progress | None = None):
        self.workdir, self.cadence, self.start = workdir, cadence, int(start)
        self.tensorboard, self.progress = tensorboard, progress
        self._bar = None
        self._t_start = time.perf_counter()

    def set_horizon(self, max_steps: int, save_every: int) -> None:
        """A new end and checkpoint cadence from inside `step` (run.fit_steps_to_s); the bar follows."""
        self.cadence = dataclasses.replace(self.cadence, max_steps=int(max_steps), save_every=int(save_every))
        if self._bar is not None:
            self._bar.total = self.cadence.max_steps
            self._bar.refresh()

    def elapsed_s(self) -> float:
        """Seconds since `run` began."""
        return time.perf_counter() - self._t_start

    def _out_of_time(self, save_s: float) -> bool:
        c = self.cadence
        return ((c.time_limit_s > 0 and self.elapsed_s() >= c.time_limit_s)
                or (c.deadline_unix > 0 and time.time() + save_s >= c.deadline_unix))

    def run(self, step: Callable[[int], Any], row: Callable[[Tick], dict | None], save: Callable[[int], None], *,
            close: Iterable[Callable[[], None]] = ()) -> dict[str, Any]:
        """Returns the last written row ({} if none). `close` (e.g. the checkpointer's) runs in the teardown,
        before the metrics writer and the bar close, whatever happened."""
        writer = MetricsWriter(self.workdir, tensorboard=self.tensorboard)
        if self.progress is not None:
            self._bar = tqdm(total=self.cadence.max_steps, initial=self.start, desc=self.progress.desc,
                             unit=self.progress.unit, dynamic_ncols=True)
        last: dict[str, Any] = {}
        done_steps, save_s = self.start, 0.0
        self._t_start = window_start = time.perf_counter()
        window_steps = 0
        try:
            while done_steps < self.cadence.max_steps:
                step(done_steps)
                done_steps += 1
                window_steps += 1
                c = self.cadence  # `step` may have set a new horizon
                out_of_time = self._out_of_time(save_s)
                done = done_steps >= c.max_steps or out_of_time
                tick = Tick(done_steps, done_steps % c.log_every == 0 or done_steps >= c.max_steps
                            or (out_of_time and c.log_on_stop), done, window_start, window_steps, self._t_start)
                metrics = row(tick)
                if metrics:
                    last = writer.write(done_steps, metrics)
                    if self._bar is not None:
                        self._bar.set_postfix(self.progress.postfix(last))
                if tick.log:
                    window_start, window_steps = time.perf_counter(), 0
                if done_steps % c.save_every == 0 or done:
                    t_save = time.perf_counter()
                    save(done_steps)
                    save_s = max(save_s, time.perf_counter() - t_save)  # a deadline leaves room for the last save
                if self._bar is not None:
                    self._bar.update(1)
                if out_of_time:
                    log.info("time limit (run.time_limit_s=%s, run.deadline_unix=%s) reached at step %d; rerun to "
                             "continue", c.time_limit_s, c.deadline_unix, done_steps)
                    break
        finally:
            for fn in close:
                fn()
            writer.close()
            if self._bar is not None:
                self._bar.close()
                self._bar = None
        return last


def restore_or_init(ckpt, tx, init_params: Callable[[], Any], abstract_params: Callable[[], Any],
                    what: str) -> tuple[Any, Any, int]:
    """(params, opt_state, completed steps) from the latest step of `ckpt` (an io.checkpoint.Checkpointer), or
    fresh ones: init_params() and tx.init at step 0. `what` names the run in the log line."""
    start = ckpt.latest_step()
    if start is None:
        params = init_params()
        return params, tx.init(params), 0
    abstract = abstract_params()
    params, opt_state, _ = ckpt.restore(start, abstract, jax.eval_shape(tx.init, abstract))
    log.info("resumed %s from %s/%d", what, ckpt.directory, start)
    return params, opt_state, start
