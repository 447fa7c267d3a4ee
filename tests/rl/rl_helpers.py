"""Shared pieces of the rl tests: a tiny policy checkpoint (random weights, LIBERO-length
instructions), controller checkpoints, and a controller that commits everything at once."""

import importlib.util
import os

import jax
import jax.numpy as jnp

from dynin_jax import model as model_lib
from dynin_jax.data.samples import compute_action_stats
from dynin_jax.data.synthetic import generate_dataset
from dynin_jax.inference import controller as ctl
from dynin_jax.io.checkpoint import Checkpointer, save_weights
from dynin_jax.train import config as config_lib

ROOT = os.path.join(os.path.dirname(__file__), "..", "..")


def load_config_module(name):
    spec = importlib.util.spec_from_file_location(f"_cfg_{name}", os.path.join(ROOT, "configs", f"{name}.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def tiny_train_config():
    d = load_config_module("stage1_oxe").get_config("tiny,data=synthetic").to_dict()
    d["layout"]["instruction_len"] = 128
    return config_lib.from_dict(d)


def write_policy_checkpoint(path, seed=0):
    """A tiny random-weight policy checkpoint (as train.py writes them) -> its checkpoints dir."""
    cfg = tiny_train_config()
    mcfg = cfg.model_config()
    _, params = model_lib.init(mcfg, jax.random.key(seed))
    stats = compute_action_stats(generate_dataset(0, 8, image_size=32, num_steps=8))
    return save_weights(path, cfg, params, stats)


def commit_all_params(cfg, key=jax.random.key(0)):
    """Controller params whose count head always picks c = 0 (accept every tentative token)."""
    p = ctl.init_params(cfg, key)
    p["count"]["w2"] = jnp.zeros_like(p["count"]["w2"])
    p["count"]["b2"] = jnp.full_like(p["count"]["b2"], -50.0).at[0].set(50.0)
    return p


def write_controller_checkpoint(path, cfg, params, step=1):
    ck = Checkpointer(path)
    ck.save(step, params, {"count": jnp.zeros((), jnp.int32)}, ctl.controller_meta(cfg, step))
    ck.close()
    return path
