"""The recipe's collect stage: expert demos per task (one resumable unit each, finished in batches of
`collect.workers` so a time limit leaves whole tasks), the training source's shards and the held-out demos."""

from __future__ import annotations

import os
import time
from typing import TYPE_CHECKING

from dynin_jax.recipes import stages as st
from dynin_jax.recipes.demos import TaskJob, build_source, collect_many, resolve_tasks

if TYPE_CHECKING:
    from dynin_jax.recipes.libero import Recipe


def run(r: Recipe) -> tuple[bool, dict, list[str]]:
    """-> (done, summary, outputs): per-task expert success and the train / held-out episode counts."""
    c = r.cfg["collect"]
    episodes, heldout = int(c["episodes_per_task"]), int(c["heldout_per_task"])
    init = c.get("init", "random")
    most = 50 if init == "fixed" else 1000  # stored states per task / init_states.MAX_DEMOS_PER_TASK
    if not 1 <= episodes <= most or not 0 <= heldout < episodes:
        raise ValueError(f"collect.episodes_per_task={episodes} must be in 1..{most} (collect.init={init!r}) and "
                         f"heldout_per_task={heldout} in [0, episodes)")
    todo, done = [], {}
    for suite, index, name, _ in resolve_tasks(r.suites(), c["tasks"]):
        unit = st.Unit(r.root, f"collect/tasks/{suite}__{index}")
        job = TaskJob(suite, index, name, r.root, episodes, heldout, int(c["num_envs"]),
                      int(c["image_size"]), c["backend"], bool(c["only_success"]), c.get("impl", "jax"),
                      c.get("renderer", "auto"), init)
        inputs = {"job": {k: v for k, v in job.__dict__.items() if k != "root"}}
        if unit.status(inputs) == "done":
            done[(suite, index)] = unit.marker()["summary"]
        else:
            todo.append((unit, inputs, job))
    workers = int(c["workers"]) or min(len(todo), os.cpu_count() or 1)
    batch, last_s = max(workers, 1), 0.0
    for i in range(0, len(todo), batch):
        if not r.fits(last_s) or r.remaining_s() <= 0:
            r.notes["collect"] = f"time limit: {len(todo) - i} tasks left; run again to continue"
            return False, {}, []
        t_batch = time.time()
        part = todo[i:i + batch]
        for unit, inputs, _ in part:
            unit.begin(inputs)
        for (unit, inputs, job), res in zip(part, collect_many([j for _, _, j in part], workers)):
            outs = res.pop("outputs")
            res["train_steps_mean"] = float(sum(res["train_steps"]) / max(len(res["train_steps"]), 1))
            res.pop("train_steps")
            unit.finish(inputs, outs, {**res, "task": job.name})
            done[(job.suite, job.index)] = {**res, "task": job.name}
        last_s = time.time() - t_batch
    train_paths = sorted(os.path.join(r.root, "demos", s, f"{v['task']}.mcap") for (s, _), v in done.items())
    written = build_source(r.root, c["source"], train_paths, r.cfg["pipeline"])
    held = r.heldout_paths()
    per_suite: dict[str, dict] = {}
    for (suite, index), v in sorted(done.items()):
        d = per_suite.setdefault(suite, {"attempted": 0, "success": 0, "train": 0, "heldout": 0})
        for k in d:
            d[k] += int(v[k])
    summary = {"tasks": {f"{s}/{i}": v for (s, i), v in sorted(done.items())}, "per_suite": per_suite,
               "expert_success": {s: d["success"] / max(d["attempted"], 1) for s, d in per_suite.items()},
               "train_episodes": sum(d["train"] for d in per_suite.values()),
               "heldout_episodes": sum(d["heldout"] for d in per_suite.values())}
    links = [os.path.join(r.root, "shards", c["source"], f) for f in
             os.listdir(os.path.join(r.root, "shards", c["source"])) if f.endswith(".mcap")]
    return True, summary, train_paths + held + written + links
