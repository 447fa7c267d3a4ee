r"""The LIBERO recipe on mjx_libero (issue 11): collect -> tokenizer -> train -> evaluate -> report.

    python -m dynin_jax.recipes.libero --config configs/libero_small.py[:tiny] --workdir DIR \
        [--stages collect,tokenizer,train,evaluate,report] [--restart train] [--time-limit-s 540] \
        [--train-budget-s 300]   # end training at the checkpoint reached after 300 s, then evaluate

Every stage is resumable: it is skipped when its done marker (DIR/<stage>/_DONE.json) names the same
inputs and every output it lists is intact; a stage that crashed or ran out of time runs again and
continues (per-task demos, tokenizer and policy checkpoints, per-task rollouts). A stage whose recorded
inputs differ from the config's stops the run unless `--restart STAGE` (which also restarts the stages
after it) clears it. Exit status: 0 when every requested stage is done, 3 when some stage is incomplete
(time limit reached, or the evaluation module is not available yet): run the same command again.

Python: `run_recipe(config_dict, workdir, stages=..., restart=(), time_limit_s=0, train_budget_s=0)
-> {stage: status}`.
"""

from __future__ import annotations

import argparse
import copy
import json
import logging
import os
import shutil
import sys
import time
from typing import Sequence

import jax

from dynin_jax.inference.policy import Policy
from dynin_jax.io import checkpoint as io_checkpoint
from dynin_jax.io.config import ConfigError, check_choice, cli_error, load_config_file, set_override
from dynin_jax.recipes import stage_collect, stage_evaluate, stage_tokenizer, stage_train, stages as st
from dynin_jax.recipes.checks import check_recipe_config
from dynin_jax.recipes.demos import resolve_suites, resolve_tasks
from dynin_jax.recipes.report import write_report
from dynin_jax.train.launch import set_gpu_xla_flags
from dynin_jax.train.preflight import check_devices

STAGES = ("collect", "tokenizer", "train", "evaluate", "report")
# inputs whose change keeps a stage's finished units (it just does the missing ones); any other change
# to a stage's recorded inputs is an InputsConflict (use another workdir or --restart)
ADDITIVE = {"collect": {"tasks"}, "tokenizer": set(), "train": set(), "evaluate": {"settings", "offline"},
            "report": {"report", "collect", "tokenizer", "train", "evaluate", "evaluate_units"}}
INCOMPLETE = 3
log = logging.getLogger("dynin_jax.recipes.libero")


# ---- config -----------------------------------------------------------------------------------------
def load_config(spec: str) -> dict:
    """'configs/libero_small.py:tiny,ablation=po_only' -> the config as a plain dict (ConfigError: no such
    file, unknown or bad variant)."""
    cfg = load_config_file(spec)
    cfg["config_spec"] = spec
    return cfg


def apply_overrides(cfg: dict, overrides: Sequence[str]) -> dict:
    """['train.optim.peak_lr=1e-4', 'evaluate.episodes=10']: each value parsed as the type of the value it
    replaces (io.config.set_override); an unknown key or a bad value is a ConfigError naming the --set."""
    cfg = copy.deepcopy(cfg)
    for o in overrides:
        key, sep, value = o.partition("=")
        if not sep:
            raise ConfigError(f"--set {o}: expected SECTION.KEY=VALUE, e.g. train.optim.peak_lr=1e-4")
        set_override(cfg, key, value, f"--set {o}")
    return cfg


# ---- the recipe ---------------------------------------------------------------------------------------
class Recipe:
    """One workdir's recipe run: which stages are done (recipes/stages.py units), this invocation's time
    budget, and the paths and checkpoints the stages (recipes/stage_*.py) share."""

    def __init__(self, cfg: dict, workdir: str, *, time_limit_s: float = 0.0, train_budget_s: float = 0.0):
        self.cfg = cfg
        self.root = os.path.abspath(workdir)
        self.t0 = time.time()
        self.time_limit_s = float(time_limit_s or 0.0)
        # > 0: this invocation trains at most this long, then the train stage is finished at the checkpoint
        # reached (an early stop the user asks for, e.g. to leave a machine hold's rest to evaluation)
        self.train_budget_s = float(train_budget_s or 0.0)
        if self.train_budget_s < 0:
            raise ValueError(f"train_budget_s={train_budget_s} must be >= 0 (0 = train to run.max_steps)")
        os.makedirs(self.root, exist_ok=True)
        self.notes: dict[str, str] = {}

    # time budget of this invocation
    def remaining_s(self) -> float:
        if self.time_limit_s <= 0:
            return float("inf")
        return self.time_limit_s - (time.time() - self.t0)

    def fits(self, estimate_s: float) -> bool:
        """Whether work that took `estimate_s` last time still fits this invocation's budget."""
        return self.remaining_s() > 1.15 * estimate_s

    def unit(self, name: str) -> st.Unit:
        return st.Unit(self.root, name)

    def marker_digest(self, stage: str) -> str | None:
        m = self.unit(stage).marker()
        return m.get("digest") if m else None

    # ---- inputs of each stage ----------------------------------------------------------------
    def suites(self) -> list[str]:
        return resolve_suites(self.cfg["suites"])

    def inputs(self, stage: str) -> dict:
        c = self.cfg
        if stage == "collect":
            return {"collect": c["collect"], "pipeline": c["pipeline"],
                    "tasks": [f"{s}/{i}" for s, i, _, _ in resolve_tasks(self.suites(), c["collect"]["tasks"])]}
        if stage == "tokenizer":
            return {"tokenizer": c["tokenizer"], "collect": self.marker_digest("collect")}
        if stage == "train":
            return {"train": c["train"], "tokenizer": self.marker_digest("tokenizer"),
                    "collect": self.marker_digest("collect")}
        if stage == "evaluate":
            e = {k: v for k, v in c["evaluate"].items() if k not in ("settings", "offline")}
            return {"evaluate": e, "settings": [s["name"] for s in c["evaluate"]["settings"]],
                    "offline": c["evaluate"]["offline"], "suites": self.suites(), "tasks": c["collect"]["tasks"],
                    "train": self.marker_digest("train")}
        if stage == "report":
            return {"report": c["report"], **{s: self.marker_digest(s) for s in STAGES[:-1]},
                    "evaluate_units": self._evaluate_unit_digests()}
        raise ValueError(f"unknown stage {stage!r}; expected one of {STAGES}")

    # ---- driver ------------------------------------------------------------------------------------
    def run(self, stages: Sequence[str] = STAGES, restart: Sequence[str] = ()) -> dict[str, str]:
        bad = [s for s in list(stages) + list(restart) if s not in STAGES]
        if bad:
            raise ValueError(f"unknown stage(s) {bad}; expected some of {list(STAGES)}")
        if restart:
            first = min(STAGES.index(s) for s in restart)
            for s in STAGES[first:]:
                log.info("restart: clearing %s", s)
                self.clear(s)
        status: dict[str, str] = {}
        self._log_invocation(stages, {"started": True})
        for stage in STAGES:
            if stage not in stages:
                continue
            if stage != "report":  # the report also shows partial results
                missing = [s for s in STAGES[:STAGES.index(stage)] if self.unit(s).marker() is None]
                if missing:
                    status[stage] = "blocked"
                    self.notes[stage] = f"needs finished stage(s) {missing} first"
                    continue
            unit = self.unit(stage)
            inputs = self.inputs(stage)
            try:
                state = unit.status(inputs)
            except st.InputsConflict:
                keys = st.diff_keys(st.read_json(unit.inputs_path), inputs)
                if not all(k.split(".")[0] in ADDITIVE[stage] for k in keys):
                    raise
                state = "fresh"  # only additive inputs changed (more tasks, settings): finished units stay
            if state == "done":
                status[stage] = "skipped"
                log.info("stage %s: done, skipped", stage)
                continue
            if self.remaining_s() <= 0:
                status[stage] = "incomplete"
                self.notes[stage] = "time limit reached before the stage started"
                continue
            if state != "resume":
                unit.begin(inputs)
            log.info("stage %s: %s", stage, "resuming" if state == "resume" else "running")
            t = time.time()
            done, summary, outputs = getattr(self, f"stage_{stage}")()
            summary = {**summary, "wall_s": round(time.time() - t, 2),
                       "device": summary.get("device") or st.device_label()}
            if done:
                unit.finish(inputs, outputs, summary)
                status[stage] = "ran"
            else:
                status[stage] = "incomplete"
        self._log_invocation(stages, status)
        return status

    def clear(self, stage: str) -> None:
        dirs = {"collect": ["collect", "demos", "heldout", "shards"], "tokenizer": ["tokenizer", "token_cache"],
                "train": ["train"], "evaluate": ["evaluate"], "report": ["report", "docs"]}[stage]
        for d in dirs:
            p = os.path.join(self.root, d)
            if os.path.isdir(p):
                shutil.rmtree(p)

    def _log_invocation(self, stages, status) -> None:
        path = os.path.join(self.root, "invocations.jsonl")
        row = {"time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "argv": sys.argv,
               "config": self.cfg.get("config_spec", ""), "stages": list(stages), "status": status,
               "wall_s": round(time.time() - self.t0, 2), "notes": self.notes, "device": st.device_label()}
        with open(path, "a") as f:
            f.write(json.dumps(row) + "\n")

    # ---- stages (recipes/stage_*.py) -----------------------------------------------------------
    def stage_collect(self):
        return stage_collect.run(self)

    def stage_tokenizer(self):
        return stage_tokenizer.run(self)

    def stage_train(self):
        return stage_train.run(self)

    def stage_evaluate(self):
        return stage_evaluate.run(self)

    def stage_report(self):
        paths = write_report(self)
        return True, {"files": [os.path.relpath(p, self.root) for p in paths]}, paths

    # ---- paths and checkpoints the stages share ------------------------------------------------
    def heldout_paths(self) -> list[str]:
        d = os.path.join(self.root, "heldout")
        if not os.path.isdir(d):
            return []
        return sorted(os.path.join(d, s, f) for s in os.listdir(d) if os.path.isdir(os.path.join(d, s))
                      for f in os.listdir(os.path.join(d, s)) if f.endswith(".mcap"))

    def train_paths(self) -> list[str]:
        src = os.path.join(self.root, "shards", self.cfg["collect"]["source"])
        return sorted(os.path.join(src, f) for f in os.listdir(src) if f.endswith(".mcap"))

    @property
    def tokenizer_dir(self) -> str:
        return os.path.join(self.root, "tokenizer")

    def vision_tokenizer_spec(self) -> str:
        return "color_grid" if self.cfg["tokenizer"]["kind"] == "color_grid" else self.tokenizer_dir

    @property
    def train_dir(self) -> str:
        return os.path.join(self.root, "train")

    def train_config(self) -> dict:
        tc = copy.deepcopy(self.cfg["train"])
        tc["data"]["path"] = os.path.join(self.root, "shards")
        tc["data"]["vision_tokenizer"] = self.vision_tokenizer_spec()
        tc["data"]["patch"] = int(self.cfg["tokenizer"]["patch"])
        if self.uses_token_cache():
            tc["data"]["vision_token_cache"] = self.token_cache_path
        return tc

    def uses_token_cache(self) -> bool:
        t = self.cfg["tokenizer"]
        return t["kind"] == "lfq" and bool(t.get("token_cache", False)) and \
            not self.cfg["pipeline"].get("augment", False)

    @property
    def token_cache_path(self) -> str:
        return os.path.join(self.root, "token_cache", "token_cache.npz")

    @property
    def checkpoint_dir(self) -> str:
        return os.path.join(self.train_dir, "checkpoints")

    def _evaluate_unit_digests(self) -> dict:
        out = {}
        for s in self.cfg["evaluate"]["settings"]:
            m = self.unit(f"evaluate/rollouts/{s['name']}").marker()
            out[s["name"]] = m.get("digest") if m else None
        m = self.unit("evaluate/offline").marker()
        out["offline"] = m.get("digest") if m else None
        return out

    def checkpoint_step(self, index: int | None = None) -> int:
        """The training step of kept checkpoint `index` (sorted by step; None or -1 = the final one)."""
        ck = io_checkpoint.Checkpointer(self.checkpoint_dir, keep=10**6)
        try:
            steps = ck.all_steps()
        finally:
            ck.close()
        if not steps:
            raise ValueError(f"no checkpoints in {self.checkpoint_dir}")
        k = -1 if index is None else int(index)
        if not -len(steps) <= k < len(steps):
            raise ValueError(f"evaluate setting checkpoint={k}: the run kept {len(steps)} checkpoints (steps {steps})"
                             "; raise train.run.keep or pick one of them")
        return int(steps[k])

    def base_policy(self, index: int | None = None):
        """A kept checkpoint (default: the final one) as a Policy, loaded once per invocation."""
        step = self.checkpoint_step(index)
        cache = self.__dict__.setdefault("_policies", {})
        if step not in cache:
            # an LFQ run's data.vision_tokenizer is the tokenizer directory, which Policy resolves itself
            cache[step] = Policy.load(os.path.join(self.checkpoint_dir, str(step)))
        return cache[step]

    def latest_step(self, directory: str) -> int | None:
        """The newest checkpoint step under `directory` (None: none saved yet)."""
        ck = io_checkpoint.Checkpointer(directory)
        try:
            return ck.latest_step()
        finally:
            ck.close()


def run_recipe(cfg: dict, workdir: str, *, stages: Sequence[str] = STAGES, restart: Sequence[str] = (),
               time_limit_s: float = 0.0, train_budget_s: float = 0.0) -> dict[str, str]:
    recipe = Recipe(cfg, workdir, time_limit_s=time_limit_s, train_budget_s=train_budget_s)
    status = recipe.run(stages, restart)
    status_notes = dict(recipe.notes)
    st.write_json(os.path.join(recipe.root, "status.json"), {"status": status, "notes": status_notes})
    return status


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m dynin_jax.recipes.libero", description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", required=True, help="configs/libero_small.py[:variant]")
    ap.add_argument("--workdir", required=True)
    ap.add_argument("--stages", default=",".join(STAGES), help=f"comma-separated subset of {','.join(STAGES)}")
    ap.add_argument("--restart", default="", help="stages to clear and run again (with every later stage)")
    ap.add_argument("--time-limit-s", type=float, default=0.0,
                    help="stop cleanly (resumable) after this many seconds; 0 = no limit")
    ap.add_argument("--train-budget-s", type=float, default=0.0,
                    help="train at most this many seconds in this invocation (wall clock from the stage start, "
                         "init and compilation included), then finish the train stage at the checkpoint reached "
                         "(before run.max_steps) and go on to evaluation; 0 = train to max_steps")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="config override, e.g. --set train.optim.peak_lr=1e-4")
    a = ap.parse_args(list(argv) if argv is not None else None)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    logging.getLogger("absl").setLevel(logging.WARNING)
    logging.getLogger("jax._src.xla_bridge").setLevel(logging.WARNING)  # "no TPU" at INFO on every start
    set_gpu_xla_flags()  # before JAX initialises its backend
    stages, restart = [s for s in a.stages.split(",") if s], [s for s in a.restart.split(",") if s]
    try:  # everything the user gave, checked before a stage runs or the workdir is made
        if not stages:
            raise ConfigError("--stages is empty; expected some of " + ",".join(STAGES))
        for flag, names in (("--stages", stages), ("--restart", restart)):
            for n in names:
                check_choice(flag, n, STAGES)
        for flag, v in (("--time-limit-s", a.time_limit_s), ("--train-budget-s", a.train_budget_s)):
            if not v >= 0:
                raise ConfigError(f"{flag} {v} must be >= 0 (0 = no limit)")
        cfg = apply_overrides(load_config(a.config), a.set)
        train = check_recipe_config(cfg, os.path.abspath(a.workdir), eval_kwargs=stage_evaluate.eval_kwargs)
        check_devices(train, jax.device_count())
    except ValueError as e:  # the checks raise nothing else for bad input; bugs keep their traceback
        cli_error(ap.prog, e)
    if not jax.config.jax_compilation_cache_dir:  # every evaluation setting builds its own decoders: the
        # programs of an earlier setting (or an earlier invocation) load from disk instead of compiling again
        jax.config.update("jax_compilation_cache_dir", os.path.join(os.path.abspath(a.workdir), ".jax_cache"))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    try:
        status = run_recipe(cfg, a.workdir, stages=stages, restart=restart, time_limit_s=a.time_limit_s,
                            train_budget_s=a.train_budget_s)
    except st.InputsConflict as e:  # the workdir holds a stage started with other inputs
        cli_error(ap.prog, e)
    print(json.dumps({"workdir": os.path.abspath(a.workdir), "status": status}))
    return 0 if all(v in ("ran", "skipped") for v in status.values()) else INCOMPLETE


if __name__ == "__main__":
    sys.exit(main())
