"""Train Dynin-Robotics in JAX.

  python train.py --config configs/stage1_oxe.py:tiny --workdir runs/tiny
  python train.py --config configs/stage1_oxe.py --config.optim.peak_lr=1e-5 --workdir runs/x

`--config FILE[:VARIANTS]` names a config file (its `kind` picks the trainer: the policy by default, `tokenizer`,
`rl`); `--config.SECTION.KEY=VALUE` overrides one field, parsed as that field's type. The whole config is checked
before anything is written: a bad flag, variant, field or value is one `train.py: error: ...` line, exit status 2.

Multi-host: set --coordinator/--num_processes/--process_id (or the usual cluster environment);
`jax.distributed.initialize` runs before anything touches a device.
"""

import logging
import os
import sys

if __name__ == "__main__":
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import jax
from absl import app, flags

from dynin_jax.io.config import ConfigError, check_choice, cli_error, load_config_file, set_override
from dynin_jax.rl import config as rl_config
from dynin_jax.rl.train import run as run_rl
from dynin_jax.train import config as config_lib
from dynin_jax.train.launch import set_gpu_xla_flags
from dynin_jax.train.loop import run as run_policy
from dynin_jax.train.preflight import check_devices, check_files
from dynin_jax.train.tokenizer import config as tokenizer_config
from dynin_jax.train.tokenizer.image_sources import SOURCES as IMAGE_SOURCES
from dynin_jax.train.tokenizer.trainer import run as run_tokenizer

PROG = "train.py"
KINDS = ("policy", "tokenizer", "rl")
OVERRIDE_PREFIXES = ("--config.", "-config.")

_CONFIG = flags.DEFINE_string("config", "configs/stage1_oxe.py:tiny", "Config file, optionally with :variant; "
                              "override a field with --config.SECTION.KEY=VALUE.")
_WORKDIR = flags.DEFINE_string("workdir", "runs/tiny", "Output directory (checkpoints, metrics).")
_COORD = flags.DEFINE_string("coordinator", None, "host:port of process 0 for multi-host runs.")
_NPROC = flags.DEFINE_integer("num_processes", None, "Number of processes (multi-host).")
_PID = flags.DEFINE_integer("process_id", None, "This process's index (multi-host).")
_DIST = flags.DEFINE_bool("distributed", False, "Call jax.distributed.initialize() from the environment.")


def split_overrides(args: list[str]) -> tuple[list[tuple[str, str, str]], list[str]]:
    """--config.KEY=VALUE / --config.KEY VALUE -> ([(KEY, VALUE, flag text)], the other arguments)."""
    overrides, rest, i = [], [], 0
    while i < len(args):
        a = args[i]
        if a == "--":
            rest += args[i:]
            break
        prefix = next((p for p in OVERRIDE_PREFIXES if a.startswith(p)), None)
        if prefix is None:
            rest.append(a)
        else:
            key, sep, value = a[len(prefix):].partition("=")
            if not sep:
                if i + 1 == len(args) or args[i + 1].startswith("--"):
                    raise ConfigError(f"{a}: expected a value (--config.{key}=VALUE)")
                i += 1
                value = args[i]
            overrides.append((key, value, f"--config.{key}={value}"))
        i += 1
    return overrides, rest


def parse_flags(argv: list[str]) -> dict:
    """absl's flags_parser: the flags, then the config file with its overrides -> the config dict for main."""
    flags.FLAGS.unparse_flags()  # a second parse in one process (tests) starts from the defaults
    try:
        overrides, rest = split_overrides(list(argv[1:]))
        extra = flags.FLAGS([argv[0], *rest])[1:]
        if extra:
            raise ConfigError(f"unexpected argument(s) {extra}; flags look like --workdir DIR")
        cfg = load_config_file(_CONFIG.value)
        for key, value, flag in overrides:
            set_override(cfg, key, value, flag)
    except (flags.Error, ConfigError) as e:
        cli_error(PROG, e)
    return cfg


def check_config(cfg_dict: dict):
    """The typed config of the config's kind, every field and every file it names checked (ValueError)."""
    kind = cfg_dict.get("kind", "policy")
    check_choice("kind", kind, KINDS)
    if kind == "tokenizer":  # configs/tokenizer_mjx.py: the LFQ image tokenizer
        cfg = tokenizer_config.from_dict(cfg_dict)
        check_choice("data.source", cfg.data.source, IMAGE_SOURCES)
        if cfg.data.source == "frames" and not os.path.exists(cfg.data.frames_path):
            raise ConfigError(f"data.frames_path={cfg.data.frames_path!r}: no such file or directory")
        return kind, cfg, None
    if kind == "rl":  # configs/rl_remask.py: PPO for the remasking controller
        cfg = rl_config.from_dict(cfg_dict)
        if cfg.policy.checkpoint:
            if not os.path.isdir(cfg.policy.checkpoint):
                raise ConfigError(f"policy.checkpoint={cfg.policy.checkpoint!r}: no such checkpoint directory")
            return kind, cfg, None
        if not cfg.policy.train:
            raise ConfigError("rl config: policy.checkpoint is empty and policy.train gives no policy to train; "
                              "pass --config configs/rl_remask.py:policy=CKPT_DIR")
        return kind, cfg, _policy_config(dict(cfg.policy.train), "policy.train")
    if {"collect", "train", "evaluate"} <= set(cfg_dict):
        raise ConfigError(f"--config {_CONFIG.value} is a LIBERO recipe config; run it with "
                          f"python -m dynin_jax.recipes.libero --config {_CONFIG.value} --workdir DIR")
    return kind, _policy_config({k: v for k, v in cfg_dict.items() if k != "kind"}), None


def _policy_config(d: dict, where: str = ""):
    """The TrainConfig of `d` with its files checked; `where` names a nested config in errors."""
    try:
        cfg = config_lib.from_dict(d)
        check_files(cfg)
    except ValueError as e:
        raise ConfigError(f"{where}: {e}" if where else str(e)) from None
    return cfg


def main(cfg_dict: dict):
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    logging.getLogger("absl").setLevel(logging.WARNING)  # Orbax logs every save step at INFO
    logging.getLogger("jax._src.xla_bridge").setLevel(logging.WARNING)  # "no TPU" at INFO on every start
    set_gpu_xla_flags()  # before JAX initialises its backend
    try:
        kind, cfg, policy_cfg = check_config(cfg_dict)
    except ValueError as e:  # the checks raise nothing else for a bad config; bugs keep their traceback
        cli_error(PROG, e)
    if _COORD.value or _DIST.value:
        jax.distributed.initialize(coordinator_address=_COORD.value, num_processes=_NPROC.value,
                                   process_id=_PID.value)
    try:
        for c in (cfg if kind == "policy" else None, policy_cfg):
            if c is not None:
                check_devices(c, jax.device_count())
    except ConfigError as e:
        cli_error(PROG, e)
    if kind == "tokenizer":
        last = run_tokenizer(cfg, _WORKDIR.value)
        print({k: v for k, v in last.items() if k in ("step", "loss", "l1", "psnr_batch") or k.startswith("eval/")})
        return
    if kind == "rl":
        last = run_rl(cfg, _WORKDIR.value, policy_checkpoint=_policy_for_rl(cfg, policy_cfg, _WORKDIR.value))
        print({k: v for k, v in last.items() if k in ("step", "return", "success", "evals_per_chunk", "approx_kl",
                                                      "clip_frac")})
        return
    cfg = _xla_attention_off_gpu(cfg)
    logging.info("jax %s on %s: %d devices, %d processes", jax.__version__, jax.default_backend(),
                 jax.device_count(), jax.process_count())
    last = run_policy(cfg, _WORKDIR.value)
    print({k: v for k, v in last.items() if k.endswith("/loss") or k == "step"})


def _xla_attention_off_gpu(cfg):
    if cfg.model.attention_impl == "cudnn" and jax.default_backend() != "gpu":
        logging.warning("attention_impl='cudnn' needs a GPU; using 'xla' on %s", jax.default_backend())
        d = cfg.to_dict()
        cfg = config_lib.from_dict({**d, "model": {**d["model"], "attention_impl": "xla"}})
    return cfg


def _policy_for_rl(cfg, train_cfg, workdir):
    """policy.checkpoint, or (empty) a policy trained on the fly from policy.train into workdir/policy."""
    if cfg.policy.checkpoint:
        return cfg.policy.checkpoint
    policy_dir = os.path.join(workdir, "policy")
    ckpt_dir = os.path.join(policy_dir, "checkpoints")
    if not os.path.isdir(os.path.join(ckpt_dir, str(train_cfg.run.max_steps))):
        logging.info("training the frozen policy of the RL run on the fly in %s", policy_dir)
        run_policy(_xla_attention_off_gpu(train_cfg), policy_dir)
    return ckpt_dir


if __name__ == "__main__":
    app.run(main, flags_parser=parse_flags)
