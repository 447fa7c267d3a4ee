"""The recipe's evaluate stage: one resumable unit of mjx_libero rollouts per setting (composition, decoding,
checkpoint), then the offline metrics on held-out demos; `eval_kwargs` maps a setting to an EvalConfig."""

from __future__ import annotations

import dataclasses
import os
import time
from typing import TYPE_CHECKING

from dynin_jax.eval import EvalConfig, run_evaluation
from dynin_jax.inference.decode_settings import DecodeSettings
from dynin_jax.inference.policy import ExecutionSettings, Policy
from dynin_jax.recipes import stages as st
from dynin_jax.recipes.demos import short_name
from dynin_jax.recipes.offline import offline_metrics

if TYPE_CHECKING:
    from dynin_jax.recipes.libero import Recipe

REPORT_MARGIN_S = 15.0  # rollouts start no task this close to the limit (the report still fits)
ROLLOUT_KEYS = ("episodes", "num_envs", "envs_per_task", "backend", "impl", "renderer", "videos", "instructions",
                "execute_steps", "tau")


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


def image_decoder(policy: Policy):
    """tokens int[N, n] -> uint8[N, S, S, 3] with the policy's vision tokenizer."""
    s = int(policy.spec.image_size)
    return lambda tokens: policy.vision.decode(tokens, s, s)


def setting_policy(r: Recipe, s: dict) -> Policy:
    """A Policy over one kept checkpoint's parameters (s['checkpoint']: its index; default the final one) with
    one setting's composition, decoding and execution (cache='none' turns context reuse off; tau overrides
    the threshold of BL presets)."""
    e = r.cfg["evaluate"]
    p = r.base_policy(s.get("checkpoint"))
    decode = DecodeSettings.preset(s["decode"], cache=s.get("cache") or "prefix")
    tau = s.get("tau", e.get("tau"))
    if tau is not None and decode.action.kind == "threshold":
        decode = decode.replace(action=dataclasses.replace(decode.action, tau=float(tau)))
    return Policy(p.params, p.graphdef, p.space, p.spec, p.stats, composition=s["composition"], decode=decode,
                  execution=ExecutionSettings(execute_steps=int(e["execute_steps"])), seed=0,
                  vision_tokenizer=p.vision, text_tokenizer=p.text, sensor_specs=p.sensor_specs)


def run(r: Recipe) -> tuple[bool, dict, list[str]]:
    """-> (done, summary, outputs): per-setting success tables, then offline.json. A time limit stops before
    a setting (or inside one, at a task boundary) and the next invocation continues there."""
    e = r.cfg["evaluate"]
    base = {"train": r.marker_digest("train"), "suites": r.suites(), "tasks": r.cfg["collect"]["tasks"]}
    summary, outputs = {"settings": {}}, []
    suites = [short_name(s) for s in r.suites()]
    for s in e["settings"]:
        unit = st.Unit(r.root, f"evaluate/rollouts/{s['name']}")
        inputs = {**base, "setting": s, **{k: e.get(k) for k in ROLLOUT_KEYS}}
        if unit.status(inputs) == "done":
            summary["settings"][s["name"]] = unit.marker()["summary"]
            outputs.append(os.path.join(unit.dir, "results.json"))
            continue
        unit.begin(inputs)
        step = r.checkpoint_step(s.get("checkpoint"))
        kwargs = eval_kwargs(s, e, checkpoint=os.path.join(r.checkpoint_dir, str(step)), out=unit.dir,
                             suites=suites, tasks=r.cfg["collect"]["tasks"])
        policy = setting_policy(r, s)
        if r.remaining_s() <= REPORT_MARGIN_S:
            r.notes["evaluate"] = f"time limit before {s['name']}; run again to continue"
            return False, {}, []
        if r.remaining_s() < float("inf"):  # every suite's tasks in flight at once; none starts late
            kwargs["deadline_unix"] = time.time() + r.remaining_s() - REPORT_MARGIN_S
        t_call = time.time()
        res = run_evaluation(EvalConfig(**kwargs), policy=policy)
        wall_s = time.time() - t_call
        if res.get("incomplete"):
            r.notes["evaluate"] = (f"time limit during {s['name']} ({res['tasks_done']} / {res['tasks_total']} "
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
    off = st.Unit(r.root, "evaluate/offline")
    off_inputs = {**base, "offline": e["offline"]}
    try:
        off_state = off.status(off_inputs)
    except st.InputsConflict:
        off_state = "fresh"  # derived numbers: recompute
    if off_state != "done":  # after the rollouts: those are the headline a time limit should not cut
        if r.remaining_s() <= 0:
            r.notes["evaluate"] = "time limit before the offline metrics; run again to continue"
            return False, {}, []
        off.begin(off_inputs)
        policy = r.base_policy()
        res = offline_metrics(policy, r.heldout_paths(), image_decoder(policy), e["offline"])
        path = st.write_json(os.path.join(off.dir, "offline.json"), res)
        off.finish(off_inputs, [path], {"file": os.path.relpath(path, r.root)})
    outputs.append(os.path.join(off.dir, "offline.json"))
    return True, summary, outputs
