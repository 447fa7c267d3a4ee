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
import sys
import time
from typing import Sequence

import jax

from dynin_jax.io import checkpoint as io_checkpoint
from dynin_jax.io.config import ConfigError, check_choice, cli_error, load_config_file, set_override
from dynin_jax.recipes import stages as st
from dynin_jax.recipes.checks import check_recipe_config
from dynin_jax.train.launch import set_gpu_xla_flags
from dynin_jax.train.preflight import check_devices

STAGES = ("collect", "tokenizer", "train", "evaluate", "report")
# inputs whose change keeps a stage's finished units (it just does the missing ones); any other change
# to a stage's recorded inputs is an InputsConflict (use another workdir or --restart)
ADDITIVE = {"collect": {"tasks"}, "tokenizer": set(), "train": set(), "evaluate": {"settings", "offline"},
            "report": {"report", "collect", "tokenizer", "train", "evaluate", "evaluate_units"}}
INCOMPLETE = 3
REPORT_MARGIN_S = 15.0  # rollouts start no task this close to the limit (the report still fits)
TRAIN_MARGIN_S = 20.0  # the train loop stops at a wall-clock deadline (after its final save) this long before the limit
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


# ---- vision tokenizer adapters ---------------------------------------------------------------------
def image_decoder(policy):
    """tokens int[N, n] -> uint8[N, S, S, 3] with the policy's vision tokenizer."""
    s = int(policy.spec.image_size)
    return lambda tokens: policy.vision.decode(tokens, s, s)


# ---- the recipe ---------------------------------------------------------------------------------------
class Recipe:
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
        from dynin_jax.recipes.demos import resolve_suites
        return resolve_suites(self.cfg["suites"])

    def inputs(self, stage: str) -> dict:
        c = self.cfg
        if stage == "collect":
            from dynin_jax.recipes.demos import resolve_tasks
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
            summary = {**summary, "wall_s": round(time.time() - t, 2), "device": summary.get("device") or _device()}
            if done:
                unit.finish(inputs, outputs, summary)
                status[stage] = "ran"
            else:
                status[stage] = "incomplete"
        self._log_invocation(stages, status)
        return status

    def clear(self, stage: str) -> None:
        import shutil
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
               "wall_s": round(time.time() - self.t0, 2), "notes": self.notes, "device": _device()}
        with open(path, "a") as f:
            f.write(json.dumps(row) + "\n")

    # ---- collect ----------------------------------------------------------------------------------
    def stage_collect(self):
        from dynin_jax.recipes.demos import TaskJob, build_source, collect_many, resolve_tasks
        c = self.cfg["collect"]
        episodes, heldout = int(c["episodes_per_task"]), int(c["heldout_per_task"])
        init = c.get("init", "random")
        most = 50 if init == "fixed" else 1000  # stored states per task / init_states.MAX_DEMOS_PER_TASK
        if not 1 <= episodes <= most or not 0 <= heldout < episodes:
            raise ValueError(f"collect.episodes_per_task={episodes} must be in 1..{most} (collect.init={init!r}) and "
                             f"heldout_per_task={heldout} in [0, episodes)")
        todo, done = [], {}
        for suite, index, name, _ in resolve_tasks(self.suites(), c["tasks"]):
            unit = st.Unit(self.root, f"collect/tasks/{suite}__{index}")
            job = TaskJob(suite, index, name, self.root, episodes, heldout, int(c["num_envs"]),
                          int(c["image_size"]), c["backend"], bool(c["only_success"]), c.get("impl", "jax"),
                          c.get("renderer", "auto"), init)
            inputs = {"job": {k: v for k, v in job.__dict__.items() if k != "root"}}
            if unit.status(inputs) == "done":
                done[(suite, index)] = unit.marker()["summary"]
            else:
                todo.append((unit, inputs, job))
        workers = int(c["workers"]) or min(len(todo), os.cpu_count() or 1)
        batch, last_s = max(workers, 1), 0.0
        for i in range(0, len(todo), batch):  # units finish in batches so a time limit leaves whole tasks
            if not self.fits(last_s) or self.remaining_s() <= 0:
                self.notes["collect"] = f"time limit: {len(todo) - i} tasks left; run again to continue"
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
        train_paths = sorted(os.path.join(self.root, "demos", s, f"{v['task']}.mcap") for (s, _), v in done.items())
        written = build_source(self.root, c["source"], train_paths, self.cfg["pipeline"])
        held = self.heldout_paths()
        per_suite: dict[str, dict] = {}
        for (suite, index), v in sorted(done.items()):
            d = per_suite.setdefault(suite, {"attempted": 0, "success": 0, "train": 0, "heldout": 0})
            for k in d:
                d[k] += int(v[k])
        summary = {"tasks": {f"{s}/{i}": v for (s, i), v in sorted(done.items())}, "per_suite": per_suite,
                   "expert_success": {s: d["success"] / max(d["attempted"], 1) for s, d in per_suite.items()},
                   "train_episodes": sum(d["train"] for d in per_suite.values()),
                   "heldout_episodes": sum(d["heldout"] for d in per_suite.values())}
        links = [os.path.join(self.root, "shards", c["source"], f) for f in
                 os.listdir(os.path.join(self.root, "shards", c["source"])) if f.endswith(".mcap")]
        return True, summary, train_paths + held + written + links

    def heldout_paths(self) -> list[str]:
        d = os.path.join(self.root, "heldout")
        if not os.path.isdir(d):
            return []
        return sorted(os.path.join(d, s, f) for s in os.listdir(d) if os.path.isdir(os.path.join(d, s))
                      for f in os.listdir(os.path.join(d, s)) if f.endswith(".mcap"))

    def train_paths(self) -> list[str]:
        src = os.path.join(self.root, "shards", self.cfg["collect"]["source"])
        return sorted(os.path.join(src, f) for f in os.listdir(src) if f.endswith(".mcap"))

    # ---- tokenizer --------------------------------------------------------------------------------
    @property
    def tokenizer_dir(self) -> str:
        return os.path.join(self.root, "tokenizer")

    def stage_tokenizer(self):
        t = self.cfg["tokenizer"]
        tcfg = t["config"]
        size = int(self.cfg["train"]["data"]["image_size"])
        if t["kind"] == "color_grid":
            from dynin_jax.tokenizers.vision.image_metrics import psnr, ssim
            from dynin_jax.recipes.demos import frame_pool
            from dynin_jax.tokenizers.vision import ColorGridTokenizer
            from dynin_jax.tokens import TokenSpace
            grid = ColorGridTokenizer(TokenSpace.by_name(self.cfg["train"]["tokens"]["space"]), patch=int(t["patch"]))
            held = frame_pool(self.heldout_paths() or self.train_paths(), stride=7, size=size,
                              max_frames=int(t["heldout_frames"]))
            rec = grid.decode(grid.encode(held), size, size)
            summary = {"kind": "color_grid", "patch": int(t["patch"]), "tokens_per_image": grid.num_tokens(size, size),
                       "eval": {"psnr": float(psnr(rec, held).mean()), "ssim": float(ssim(rec, held).mean())}}
            return True, summary, []
        from dynin_jax.recipes.demos import frame_pool
        from dynin_jax.train.tokenizer.trainer import run as run_tokenizer
        import numpy as np
        if int(tcfg["data"]["image_size"]) != size:
            raise ValueError(f"tokenizer.config.data.image_size={tcfg['data']['image_size']} != "
                             f"train.data.image_size={size}")
        frames = frame_pool(self.train_paths(), stride=int(t["frame_stride"]), max_frames=int(t["max_frames"]),
                            size=size, seed=int(tcfg["data"]["seed"]))
        held = frame_pool(self.heldout_paths() or self.train_paths(), stride=7, size=size,
                          max_frames=int(t["heldout_frames"]), seed=1)
        bs, seed = int(tcfg["data"]["batch_size"]), int(tcfg["data"]["seed"])

        def source(step: int):
            return frames[np.random.default_rng([seed, step]).integers(0, len(frames), bs)]

        cfg = copy.deepcopy(tcfg)
        own = float(cfg["run"].get("time_limit_s") or 0.0)
        budget_cut = self.remaining_s() < (own if own > 0 else float("inf"))
        if budget_cut:
            cfg["run"]["time_limit_s"] = max(self.remaining_s() - 30.0, 1.0)
        last = run_tokenizer(cfg, self.tokenizer_dir, image_source=source, heldout=held)
        ck = io_checkpoint.Checkpointer(os.path.join(self.tokenizer_dir, "checkpoints"))
        try:
            step = ck.latest_step()
        finally:
            ck.close()
        if step is None or (budget_cut and step < int(cfg["run"]["max_steps"])):
            self.notes["tokenizer"] = f"time limit: tokenizer at step {step}"
            return False, {}, []
        summary = {"kind": "lfq", "step": int(step), "frames": int(len(frames)), "heldout_frames": int(len(held)),
                   "eval": {k[5:]: v for k, v in last.items() if k.startswith("eval/")},
                   "tokens_per_image": (size // int(tcfg["model"]["downsample"])) ** 2}
        outs = [os.path.join(self.tokenizer_dir, "checkpoints", str(step)),
                os.path.join(self.tokenizer_dir, "metrics.jsonl")]
        return True, summary, outs

    def vision_tokenizer_spec(self) -> str:
        return "color_grid" if self.cfg["tokenizer"]["kind"] == "color_grid" else self.tokenizer_dir

    # ---- train ------------------------------------------------------------------------------------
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

    def ensure_token_cache(self) -> None:
        """Every training frame through the frozen tokenizer once (data/token_cache.py), as a unit."""
        from dynin_jax.data.token_cache import build_token_cache
        from dynin_jax.tokenizers.vision.checkpoint_io import load_tokenizer
        from dynin_jax.tokens import TokenSpace
        unit = st.Unit(self.root, "token_cache")
        inputs = {"tokenizer": self.marker_digest("tokenizer"), "collect": self.marker_digest("collect"),
                  "image_size": self.cfg["train"]["data"]["image_size"]}
        try:
            if unit.status(inputs) == "done":
                return
        except st.InputsConflict:
            pass  # derived from the two stages: rebuild
        unit.begin(inputs)
        space = TokenSpace.by_name(self.cfg["train"]["tokens"]["space"])
        encode, _, _ = load_tokenizer(self.tokenizer_dir, space=space, batch_size=256)
        info = build_token_cache(self.train_paths(), encode, image_size=int(inputs["image_size"]),
                                 out_path=self.token_cache_path, meta={"tokenizer": self.tokenizer_dir})
        unit.finish(inputs, [self.token_cache_path], info)

    def stage_train(self):
        import jax

        from dynin_jax.train import config as config_lib
        from dynin_jax.train.loop import run as run_train
        tc = self.train_config()
        if self.uses_token_cache():
            self.ensure_token_cache()
        if tc["model"]["attention_impl"] == "cudnn" and jax.default_backend() != "gpu":
            log.warning("attention_impl='cudnn' needs a GPU; using 'xla' on %s", jax.default_backend())
            tc["model"]["attention_impl"] = "xla"
        limit_deadline = early_deadline = float("inf")
        if self.remaining_s() < float("inf"):  # a deadline: init and compilation count against it too
            limit_deadline = time.time() + max(self.remaining_s() - TRAIN_MARGIN_S, 1.0)
        if self.train_budget_s > 0:
            early_deadline = time.time() + self.train_budget_s
        if min(limit_deadline, early_deadline) < float("inf"):
            tc["run"]["deadline_unix"] = min(limit_deadline, early_deadline)
        cfg = config_lib.from_dict(tc)
        st.write_json(os.path.join(self.train_dir, "train_config.json"), tc)
        last = run_train(cfg, self.train_dir)
        if cfg.run.fit_steps_to_s > 0:  # the horizon the run fitted to its time (train/config.json, as it ran)
            cfg = config_lib.from_dict(st.read_json(os.path.join(self.train_dir, "config.json")))
        ck = io_checkpoint.Checkpointer(os.path.join(self.train_dir, "checkpoints"))
        try:
            step = ck.latest_step()
        finally:
            ck.close()
        stopped_early = None
        if step is not None and 0 < step < cfg.run.max_steps and early_deadline < limit_deadline:
            # the train budget, not the invocation's time limit, ended the loop: accept this checkpoint
            stopped_early = f"stopped early by the train budget ({self.train_budget_s:g} s) at step {step} " \
                            f"of {cfg.run.max_steps}"
            log.info("train: %s", stopped_early)
        if step is None or (step < cfg.run.max_steps and stopped_early is None):
            self.notes["train"] = f"time limit: policy at step {step} of {cfg.run.max_steps}"
            return False, {}, []
        from dynin_jax import model as model_lib
        n_params = model_lib.count_params(model_lib.abstract_params(cfg.model_config())[1])
        summary = {"step": int(step), "params": int(n_params), "device": _device(),
                   "last": {k: v for k, v in (last or {}).items() if isinstance(v, (int, float))}}
        if stopped_early:
            summary["stopped_early"] = stopped_early
            self.notes["train"] = stopped_early
        outs = [os.path.join(self.train_dir, "checkpoints", str(step)), os.path.join(self.train_dir, "metrics.jsonl")]
        return True, summary, outs

    @property
    def checkpoint_dir(self) -> str:
        return os.path.join(self.train_dir, "checkpoints")

    # ---- evaluate ---------------------------------------------------------------------------------
    def _evaluate_unit_digests(self) -> dict:
        out = {}
        for s in self.cfg["evaluate"]["settings"]:
            m = self.unit(f"evaluate/rollouts/{s['name']}").marker()
            out[s["name"]] = m.get("digest") if m else None
        m = self.unit("evaluate/offline").marker()
        out["offline"] = m.get("digest") if m else None
        return out

    def stage_evaluate(self):
        from dynin_jax.recipes.offline import offline_metrics
        e = self.cfg["evaluate"]
        base = {"train": self.marker_digest("train"), "suites": self.suites(), "tasks": self.cfg["collect"]["tasks"]}
        complete, summary, outputs = True, {"settings": {}}, []
        from dynin_jax.eval import EvalConfig, run_evaluation
        from dynin_jax.recipes.demos import short_name
        suites = [short_name(s) for s in self.suites()]
        for s in e["settings"]:
            unit = st.Unit(self.root, f"evaluate/rollouts/{s['name']}")
            keys = ("episodes", "num_envs", "envs_per_task", "backend", "impl", "renderer", "videos", "instructions",
                    "execute_steps", "tau")
            inputs = {**base, "setting": s, **{k: e.get(k) for k in keys}}
            if unit.status(inputs) == "done":
                summary["settings"][s["name"]] = unit.marker()["summary"]
                outputs.append(os.path.join(unit.dir, "results.json"))
                continue
            unit.begin(inputs)
            step = self.checkpoint_step(s.get("checkpoint"))
            kwargs = eval_kwargs(s, e, checkpoint=os.path.join(self.checkpoint_dir, str(step)), out=unit.dir,
                                 suites=suites, tasks=self.cfg["collect"]["tasks"])
            policy = self.setting_policy(s)
            if self.remaining_s() <= REPORT_MARGIN_S:
                self.notes["evaluate"] = f"time limit before {s['name']}; run again to continue"
                return False, {}, []
            if self.remaining_s() < float("inf"):  # every suite's tasks in flight at once; none starts late
                kwargs["deadline_unix"] = time.time() + self.remaining_s() - REPORT_MARGIN_S
            t_call = time.time()
            res = run_evaluation(EvalConfig(**kwargs), policy=policy)
            wall_s = time.time() - t_call
            if res.get("incomplete"):
                self.notes["evaluate"] = (f"time limit during {s['name']} ({res['tasks_done']} / {res['tasks_total']} "
                                          f"tasks stored); run again to continue")
                return False, {}, []
            path = os.path.join(unit.dir, "results.json")
            if not os.path.exists(path):
                st.write_json(path, res)
            # a setting resumed after a time limit counts the wall time of its last part
            short = {**{k: res.get(k) for k in ("per_suite", "macro_average", "episodes")}, "wall_s": round(wall_s, 2),
                     "checkpoint_step": step}
            unit.finish(inputs, [path], short)
            summary["settings"][s["name"]] = short
            outputs.append(path)
        off = st.Unit(self.root, "evaluate/offline")
        off_inputs = {**base, "offline": e["offline"]}
        try:
            off_state = off.status(off_inputs)
        except st.InputsConflict:
            off_state = "fresh"  # derived numbers: recompute
        if off_state != "done":  # after the rollouts: those are the headline a time limit should not cut
            if self.remaining_s() <= 0:
                self.notes["evaluate"] = "time limit before the offline metrics; run again to continue"
                return False, {}, []
            off.begin(off_inputs)
            policy = self.base_policy()
            res = offline_metrics(policy, self.heldout_paths(), image_decoder(policy), e["offline"])
            path = st.write_json(os.path.join(off.dir, "offline.json"), res)
            off.finish(off_inputs, [path], {"file": os.path.relpath(path, self.root)})
        outputs.append(os.path.join(off.dir, "offline.json"))
        return complete, summary, outputs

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
            from dynin_jax.inference.policy import Policy
            # an LFQ run's data.vision_tokenizer is the tokenizer directory, which Policy resolves itself
            cache[step] = Policy.load(os.path.join(self.checkpoint_dir, str(step)))
        return cache[step]

    def setting_policy(self, s: dict):
        """A Policy over one kept checkpoint's parameters (s['checkpoint']: its index; default the final one) with
        one setting's composition, decoding and execution (cache='none' turns context reuse off; tau overrides
        the threshold of BL presets)."""
        import dataclasses

        from dynin_jax.inference.decode_settings import DecodeSettings
        from dynin_jax.inference.policy import ExecutionSettings, Policy
        e = self.cfg["evaluate"]
        p = self.base_policy(s.get("checkpoint"))
        decode = DecodeSettings.preset(s["decode"], cache=s.get("cache") or "prefix")
        tau = s.get("tau", e.get("tau"))
        if tau is not None and decode.action.kind == "threshold":
            decode = decode.replace(action=dataclasses.replace(decode.action, tau=float(tau)))
        return Policy(p.params, p.graphdef, p.space, p.spec, p.stats, composition=s["composition"], decode=decode,
                      execution=ExecutionSettings(execute_steps=int(e["execute_steps"])), seed=0,
                      vision_tokenizer=p.vision, text_tokenizer=p.text, sensor_specs=p.sensor_specs)

    # ---- report -----------------------------------------------------------------------------------
    def stage_report(self):
        from dynin_jax.recipes.report import write_report
        paths = write_report(self)
        return True, {"files": [os.path.relpath(p, self.root) for p in paths]}, paths


# ---- EvalConfig of dynin_jax.eval (the rollout harness) ---------------------------------------------
def eval_kwargs(setting: dict, e: dict, *, checkpoint: str, out: str, suites: list[str], tasks: str) -> dict:
    """EvalConfig keyword arguments of one rollout setting (the policy object itself is passed to
    run_evaluation, so decode / composition here only label and fingerprint the results)."""
    tracks = e.get("instructions") or ""
    return {
        "out": out, "env": "mjx_libero", "policy": "checkpoint", "checkpoint": checkpoint, "suites": tuple(suites),
        "tasks": tuple(int(x) for x in str(tasks).split(",") if str(x).strip()) or None,
        "episodes": int(setting.get("episodes") or e["episodes"]), "composition": setting["composition"],
        "decode": setting["decode"], "tau": setting.get("tau"), "execute_steps": int(e["execute_steps"]),
        "instructions": tuple(t for t in tracks.split(",") if t) if tracks not in ("", "direct") else None,
        "num_envs": int(e["num_envs"]), "envs_per_task": e.get("envs_per_task"), "backend": e["backend"],
        "impl": e.get("impl", "jax"), "renderer": e.get("renderer", "auto"), "videos": int(e["videos"]),
        "progress": False,
        "workers": int(e.get("workers", 1)), "worker_kind": e.get("worker_kind", "thread")}


def _device() -> str:
    try:
        import jax
        d = jax.devices()[0]
        return f"{jax.default_backend()}:{getattr(d, 'device_kind', str(d))} x{jax.device_count()}"
    except Exception:  # noqa: BLE001 - informational only
        return "unknown"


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
        train = check_recipe_config(cfg, os.path.abspath(a.workdir), eval_kwargs=eval_kwargs)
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
