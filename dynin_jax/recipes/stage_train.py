"""The recipe's train stage: the policy trainer (train/loop.py) on the collected shards, with the invocation's
time limit and `--train-budget-s` as wall-clock deadlines, and the LFQ token cache built first when asked."""

from __future__ import annotations

import logging
import os
import time
from typing import TYPE_CHECKING

import jax

from dynin_jax import model as model_lib
from dynin_jax.data.token_cache import build_token_cache
from dynin_jax.recipes import stages as st
from dynin_jax.tokenizers.vision.checkpoint_io import load_tokenizer
from dynin_jax.tokens import TokenSpace
from dynin_jax.train import config as config_lib, loop as train_loop

if TYPE_CHECKING:
    from dynin_jax.recipes.libero import Recipe

TRAIN_MARGIN_S = 20.0  # the train loop stops at a wall-clock deadline (after its final save) this long before the limit
log = logging.getLogger("dynin_jax.recipes.libero")


def ensure_token_cache(r: Recipe) -> None:
    """Every training frame through the frozen tokenizer once (data/token_cache.py), as a unit."""
    unit = st.Unit(r.root, "token_cache")
    inputs = {"tokenizer": r.marker_digest("tokenizer"), "collect": r.marker_digest("collect"),
              "image_size": r.cfg["train"]["data"]["image_size"]}
    try:
        if unit.status(inputs) == "done":
            return
    except st.InputsConflict:
        pass  # derived from the two stages: rebuild
    unit.begin(inputs)
    space = TokenSpace.by_name(r.cfg["train"]["tokens"]["space"])
    encode, _, _ = load_tokenizer(r.tokenizer_dir, space=space, batch_size=256)
    info = build_token_cache(r.train_paths(), encode, image_size=int(inputs["image_size"]),
                             out_path=r.token_cache_path, meta={"tokenizer": r.tokenizer_dir})
    unit.finish(inputs, [r.token_cache_path], info)


def run(r: Recipe) -> tuple[bool, dict, list[str]]:
    """-> (done, summary, outputs): the step reached, the parameter count and the last metrics row. Done at
    run.max_steps (or the fitted horizon), or earlier when the train budget, not the time limit, ended it."""
    tc = r.train_config()
    if r.uses_token_cache():
        ensure_token_cache(r)
    if tc["model"]["attention_impl"] == "cudnn" and jax.default_backend() != "gpu":
        log.warning("attention_impl='cudnn' needs a GPU; using 'xla' on %s", jax.default_backend())
        tc["model"]["attention_impl"] = "xla"
    limit_deadline = early_deadline = float("inf")
    if r.remaining_s() < float("inf"):  # a deadline: init and compilation count against it too
        limit_deadline = time.time() + max(r.remaining_s() - TRAIN_MARGIN_S, 1.0)
    if r.train_budget_s > 0:
        early_deadline = time.time() + r.train_budget_s
    if min(limit_deadline, early_deadline) < float("inf"):
        tc["run"]["deadline_unix"] = min(limit_deadline, early_deadline)
    cfg = config_lib.from_dict(tc)
    st.write_json(os.path.join(r.train_dir, "train_config.json"), tc)
    last = train_loop.run(cfg, r.train_dir)
    if cfg.run.fit_steps_to_s > 0:  # the horizon the run fitted to its time (train/config.json, as it ran)
        cfg = config_lib.from_dict(st.read_json(os.path.join(r.train_dir, "config.json")))
    step = r.latest_step(r.checkpoint_dir)
    stopped_early = None
    if step is not None and 0 < step < cfg.run.max_steps and early_deadline < limit_deadline:
        # the train budget, not the invocation's time limit, ended the loop: accept this checkpoint
        stopped_early = f"stopped early by the train budget ({r.train_budget_s:g} s) at step {step} " \
                        f"of {cfg.run.max_steps}"
        log.info("train: %s", stopped_early)
    if step is None or (step < cfg.run.max_steps and stopped_early is None):
        r.notes["train"] = f"time limit: policy at step {step} of {cfg.run.max_steps}"
        return False, {}, []
    n_params = model_lib.count_params(model_lib.abstract_params(cfg.model_config())[1])
    summary = {"step": int(step), "params": int(n_params), "device": st.device_label(),
               "last": {k: v for k, v in (last or {}).items() if isinstance(v, (int, float))}}
    if stopped_early:
        summary["stopped_early"] = stopped_early
        r.notes["train"] = stopped_early
    outs = [os.path.join(r.checkpoint_dir, str(step)), os.path.join(r.train_dir, "metrics.jsonl")]
    return True, summary, outs
