"""Train Dynin-Robotics in JAX.

  python train.py --config configs/stage1_oxe.py:tiny --workdir runs/tiny
  python train.py --config configs/stage1_oxe.py --config.optim.peak_lr=1e-5 --workdir runs/x

Multi-host: set --coordinator/--num_processes/--process_id (or the usual cluster environment);
`jax.distributed.initialize` runs before anything touches a device.
"""

import logging
import os
import sys

from absl import app, flags
from ml_collections import config_flags

_CONFIG = config_flags.DEFINE_config_file("config", "configs/stage1_oxe.py:tiny",
                                          "Config file, optionally with :variant.")
_WORKDIR = flags.DEFINE_string("workdir", "runs/tiny", "Output directory (checkpoints, metrics).")
_COORD = flags.DEFINE_string("coordinator", None, "host:port of process 0 for multi-host runs.")
_NPROC = flags.DEFINE_integer("num_processes", None, "Number of processes (multi-host).")
_PID = flags.DEFINE_integer("process_id", None, "This process's index (multi-host).")
_DIST = flags.DEFINE_bool("distributed", False, "Call jax.distributed.initialize() from the environment.")


def main(argv):
    del argv
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    logging.getLogger("absl").setLevel(logging.WARNING)  # Orbax logs every save step at INFO
    cfg_dict = _CONFIG.value.to_dict()
    from dynin_jax.train.launch import set_gpu_xla_flags
    set_gpu_xla_flags()  # before JAX initialises its backend
    import jax
    if _COORD.value or _DIST.value:
        jax.distributed.initialize(coordinator_address=_COORD.value, num_processes=_NPROC.value,
                                   process_id=_PID.value)
    if cfg_dict.get("kind") == "tokenizer":  # configs/tokenizer_mjx.py: the LFQ image tokenizer
        from dynin_jax.tokenizers.vision.lfq_trainer import run as run_tokenizer
        last = run_tokenizer(cfg_dict, _WORKDIR.value)
        print({k: v for k, v in last.items() if k in ("step", "loss", "l1", "psnr_batch") or k.startswith("eval/")})
        return
    if cfg_dict.get("kind") == "rl":  # configs/rl_remask.py: PPO for the remasking controller
        from dynin_jax.rl.train import run as run_rl
        last = run_rl(cfg_dict, _WORKDIR.value, policy_checkpoint=_policy_for_rl(cfg_dict, _WORKDIR.value))
        print({k: v for k, v in last.items() if k in ("step", "return", "success", "evals_per_chunk", "approx_kl",
                                                      "clip_frac")})
        return
    from dynin_jax.train import config as config_lib
    from dynin_jax.train.loop import run
    cfg = config_lib.from_dict(cfg_dict)
    if cfg.model.attention_impl == "cudnn" and jax.default_backend() != "gpu":
        logging.warning("attention_impl='cudnn' needs a GPU; using 'xla' on %s", jax.default_backend())
        cfg = config_lib.from_dict({**cfg.to_dict(), "model": {**cfg.to_dict()["model"], "attention_impl": "xla"}})
    logging.info("jax %s on %s: %d devices, %d processes", jax.__version__, jax.default_backend(),
                 jax.device_count(), jax.process_count())
    last = run(cfg, _WORKDIR.value)
    print({k: v for k, v in last.items() if k.endswith("/loss") or k == "step"})


def _policy_for_rl(cfg_dict, workdir):
    """policy.checkpoint, or (empty) a policy trained on the fly from policy.train into workdir/policy."""
    policy = cfg_dict.get("policy") or {}
    if policy.get("checkpoint"):
        return policy["checkpoint"]
    if not policy.get("train"):
        raise ValueError("rl config: policy.checkpoint is empty and policy.train gives no policy to train; "
                         "pass --config configs/rl_remask.py:policy=CKPT_DIR")
    from dynin_jax.train import config as config_lib
    from dynin_jax.train.loop import run
    train_cfg = config_lib.from_dict(policy["train"])
    policy_dir = os.path.join(workdir, "policy")
    ckpt_dir = os.path.join(policy_dir, "checkpoints")
    if not os.path.isdir(os.path.join(ckpt_dir, str(train_cfg.run.max_steps))):
        logging.info("training the frozen policy of the RL run on the fly in %s", policy_dir)
        run(train_cfg, policy_dir)
    return ckpt_dir


if __name__ == "__main__":
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    app.run(main)
