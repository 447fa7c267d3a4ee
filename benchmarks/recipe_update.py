"""The LIBERO recipe's optimizer update at its own shapes: the trainer with the host feed, with the
accelerator-resident feed (data.feed='device'), and the same grad fns and AdamW on pre-placed batches
(device only), side by side, for each model preset and per-request batch.

  python benchmarks/recipe_update.py                                   # configs/libero_small.py:fast shapes
  python benchmarks/recipe_update.py --presets mini,base,small --batches 32,64 --feeds device,device_only
  python benchmarks/recipe_update.py --presets small --space dynin_omni --batches 32 --instruction-len 128 \\
      --proprio-bins 0                                                 # the recipe before issue 31 (298 tokens)
  python benchmarks/recipe_update.py --presets tiny --space tiny --image-tokens 16 --episodes 8 --steps 12 \\
      --batches 8 --updates 3 --dtype float32 --attention xla --proprio-bins 32   # CPU smoke

Episodes are random tokens of the recipe's sizes (image tokens per frame, instruction bytes, proprio window),
so the layouts, the bank and the schedule are the recipe's. One JSON line per (preset, batch, feed): ms per
update, updates/s, tokens/s and MFU (model FLOPs as benchmarks/train_mfu.py counts them: 3 x forward, full
attention, head on the target span).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from dynin_jax.train.launch import set_gpu_xla_flags  # noqa: E402

set_gpu_xla_flags()

import jax  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks.common import emit, forward_flops  # noqa: E402
from dynin_jax.train.sample_bank import SampleBank  # noqa: E402
from dynin_jax.data.samples import ExampleSampler, TokenizedEpisode, proprio_spec  # noqa: E402
from dynin_jax.objectives import Objective, target_vocab_range  # noqa: E402
from dynin_jax.recipes.libero import load_config  # noqa: E402
from dynin_jax.tokenizers.action import ActionStats  # noqa: E402
from dynin_jax.tokens import TokenSpace  # noqa: E402
from dynin_jax.train import config as config_lib  # noqa: E402
from dynin_jax.train.data_feed import BatchFeed, GoalDropoutFeed  # noqa: E402
from dynin_jax.train.device_feed import DeviceFeed  # noqa: E402
from dynin_jax.train.loop import Trainer  # noqa: E402

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
FEEDS = ("host", "device", "device_only")


def random_episodes(n: int, steps: int, image_tokens: int, space, rng) -> list[TokenizedEpisode]:
    """LIBERO-sized episodes of random ids: T+1 frames, an 88-byte instruction, 7-D actions, 8-D proprio."""
    v0 = space.vision_start
    out = []
    for _ in range(n):
        T = int(rng.integers(steps - steps // 5, steps + steps // 5 + 1))
        a = rng.uniform(-1, 1, (T, 7)).astype(np.float32)
        a[:, 6] = rng.integers(0, 2, T)
        out.append(TokenizedEpisode(image_tokens=rng.integers(v0, v0 + 8192 if space.vision_size >= 8192 else
                                                             v0 + space.vision_size, (T + 1, image_tokens)).astype(np.int32),
                                    instruction=rng.integers(97, 123, 88).astype(np.int32), actions=a,
                                    source="mjx_libero", proprio=rng.normal(size=(T + 1, 8)).astype(np.float32)))
    return out


def train_config(args, preset: str, batch: int) -> config_lib.TrainConfig:
    d = load_config(os.path.join(ROOT, "configs", "libero_small.py") + ":fast")["train"]
    d["model"].update(preset=preset, dtype=args.dtype, attention_impl=args.attention)
    d["tokens"]["space"] = args.space
    d["layout"].update(image_tokens=args.image_tokens, instruction_len=args.instruction_len,
                       sensor_lens=[8] if args.proprio_bins else [])
    d["data"].update(batch_size=batch, source="synthetic", num_episodes=1, episode_steps=8,  # feed set below
                     vision_tokenizer="color_grid", proprio_bins=args.proprio_bins)
    d["run"].update(fit_steps_to_s=0.0, progress=False, tensorboard=False)
    return config_lib.from_dict(d)


def update_flops(trainer: Trainer, n: int) -> tuple[float, int]:
    """(model FLOPs, tokens) of update n's requests."""
    cfg, space, mcfg = trainer.cfg, trainer.space, trainer.model_cfg
    flops = tokens = 0
    for obj in trainer.schedule.at(n):
        lay = trainer.layouts[obj]
        vs, ve = target_vocab_range(lay, space, cfg.tokens.num_bins)
        flops += 3 * cfg.data.batch_size * forward_flops(mcfg, lay.length, lay.target.length, ve - vs)
        tokens += cfg.data.batch_size * lay.length
    return flops, tokens


def time_updates(step, n_warm: int, n: int) -> float:
    """Seconds per update of `step(i)` (returns the state to block on) over n updates after n_warm."""
    state = None
    for i in range(n_warm):
        state = step(i)
    jax.block_until_ready(state)
    t0 = time.perf_counter()
    for i in range(n_warm, n_warm + n):
        state = step(i)
    jax.block_until_ready(state)
    return (time.perf_counter() - t0) / n


def run_one(args, preset: str, batch: int, episodes) -> None:
    cfg = train_config(args, preset, batch)
    trainer = Trainer(cfg, os.path.join(args.workdir, f"{preset}_{batch}"))
    space = trainer.space
    stats = {"mjx_libero": ActionStats.from_data(np.concatenate([e.actions for e in episodes]))}
    sampler = ExampleSampler(episodes, stats, space, cfg.tokens.num_bins, cfg.data.action_horizon,
                             cfg.layout.tu_frames,
                             proprio_spec(episodes, cfg.data.proprio_bins) if cfg.data.proprio_bins else None)
    t0 = time.perf_counter()
    bank = SampleBank.build(sampler, trainer.layouts)
    bank_s = time.perf_counter() - t0
    period = len(trainer.schedule.period) // cfg.objectives.requests_per_step  # updates in a schedule period
    flops, tokens = map(sum, zip(*(update_flops(trainer, n) for n in range(period))))
    flops, tokens = flops / period, tokens / period
    dev = jax.devices()[0]
    common = dict(bench="recipe_update", device=dev.device_kind, backend=jax.default_backend(), jax=jax.__version__,
                  preset=preset, batch=batch, requests=cfg.objectives.requests_per_step, space=space.name,
                  params=int(trainer.model_cfg.num_params()), seq={o.value: trainer.layouts[o].length
                                                                   for o in trainer.layouts},
                  bank_gib=round(bank.nbytes / 2**30, 3), bank_build_s=round(bank_s, 2))
    for feed in args.feeds.split(","):
        if feed not in FEEDS:
            raise SystemExit(f"recipe_update.py: error: --feeds {feed!r}; expected some of {FEEDS}")
        state = trainer.init_state(jax.random.key(0))
        if feed == "host":
            trainer._feed = GoalDropoutFeed(BatchFeed(sampler, trainer.layouts, space, batch, cfg.data.seed),
                                            trainer.layouts[Objective.PO], cfg.objectives.po_goal_dropout,
                                            cfg.data.seed)
        else:
            trainer._feed = DeviceFeed(bank, trainer.layouts, trainer.mesh, global_batch=batch, seed=cfg.data.seed,
                                       goal_dropout=cfg.objectives.po_goal_dropout)
        if feed == "device_only":  # the update's device work alone: one gathered batch per objective, reused
            fixed = {o: trainer.device_batch(o, 0, 0) for o in trainer.layouts}
            trainer.device_batch = lambda obj, n, r: fixed[obj]  # noqa: E731 - instance override for timing
        box = [state]

        def step(i):
            box[0], _ = trainer.train_step(box[0])
            return box[0].params
        s = time_updates(step, max(args.warmup, period), args.updates)
        if feed == "device_only":
            del trainer.device_batch
        emit({**common, "feed": feed, "update_ms": round(1e3 * s, 3), "updates_per_s": round(1 / s, 2),
              "tokens_per_s": round(tokens / s), "tflops": round(flops / s / 1e12, 2),
              "mfu": round(flops / s / (args.peak_tflops * 1e12), 4)})


def main(argv=None):
    p = argparse.ArgumentParser(prog="recipe_update.py", description=__doc__.split("\n\n")[0])
    p.add_argument("--presets", default="base")
    p.add_argument("--batches", default="64")
    p.add_argument("--feeds", default=",".join(FEEDS))
    p.add_argument("--space", default="compact")
    p.add_argument("--image-tokens", type=int, default=64)
    p.add_argument("--instruction-len", type=int, default=96, help="128: the layout before the fast recipe")
    p.add_argument("--proprio-bins", type=int, default=256, help="0: no proprio window (the layout before it)")
    p.add_argument("--episodes", type=int, default=500)
    p.add_argument("--steps", type=int, default=130, help="mean transitions per episode")
    p.add_argument("--dtype", default="bfloat16")
    p.add_argument("--attention", default="cudnn" if jax.default_backend() == "gpu" else "xla")
    p.add_argument("--warmup", type=int, default=5, help="untimed updates (at least one schedule period)")
    p.add_argument("--updates", type=int, default=40)
    p.add_argument("--peak-tflops", type=float, default=989.0, help="dense bf16 peak per device")
    p.add_argument("--workdir", default="/tmp/recipe_update")
    args = p.parse_args(argv)
    space = TokenSpace.by_name(args.space)
    episodes = random_episodes(args.episodes, args.steps, args.image_tokens, space, np.random.default_rng(0))
    for preset in args.presets.split(","):
        for batch in (int(b) for b in args.batches.split(",")):
            run_one(args, preset, batch, episodes)


if __name__ == "__main__":
    main()
