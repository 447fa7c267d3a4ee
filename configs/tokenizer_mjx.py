r"""Small MAGViT-v2 LFQ image tokenizer for simulator images (issue 4; used when upstream weights
are absent). Trains on generated tabletop scenes until MJX renders land (data.source).

Run (tiny, CPU, ~1-2 minutes; 32 px reach renders, x8 -> 16 tokens, 8 bits = the tiny token space):
  python train.py --config configs/tokenizer_mjx.py:tiny --workdir runs/tok_tiny

Run (GPU, 128 px, x8 -> 256 tokens, 13 bits = 8192 codes of the dynin_omni space, <= 10 min):
  python train.py --config configs/tokenizer_mjx.py:minutes=9 --workdir runs/tok_x8
  python train.py --config configs/tokenizer_mjx.py:downsample=16,minutes=9 --workdir runs/tok_x16

Variants (comma-separated): `tiny`, `downsample=8|16`, `bits=N`, `size=N` (image px),
`steps=N` (max and schedule length), `minutes=M` (wall-clock limit, then eval + save),
`batch=N`, `ch=N`. Any field: --config.loss.entropy=0.05 etc.
The main trainer loads the result by path: `load_tokenizer("runs/tok_x8")` (see
dynin_jax/tokenizers/vision/checkpoint_io.py).
"""

import ml_collections

from dynin_jax.io.config import parse_variants


def get_config(arg: str = ""):
    args = parse_variants(arg, {"tiny": bool, "downsample": int, "bits": int, "size": int, "steps": int,
                                "minutes": float, "batch": int, "ch": int})
    c = ml_collections.ConfigDict()
    c.kind = "tokenizer"  # train.py dispatches on this to dynin_jax.train.tokenizer.trainer.run
    c.model = dict(preset="small", downsample=8, ch=64, bits=13, num_res_blocks=2, num_groups=32,
                   dtype="bfloat16", overrides={})
    c.tokens = dict(space="dynin_omni")
    c.data = dict(source="scenes", image_size=128, batch_size=32, heldout_size=256, seed=0,
                  reach_episodes=256)
    # commit 0.25 (upstream beta) collapsed code usage to 4% on 32 px scenes in 300 CPU steps; 0.02
    # kept 56% at the same reconstruction error
    c.loss = dict(l1=1.0, l2=1.0, commit=0.02, entropy=0.1, entropy_mode="codebook",
                  entropy_max_tokens=4096, entropy_temperature=1.0)
    # 32 px CPU probe, 1500 steps: peak_lr 1.5e-3 -> 21.3 dB held-out, 4e-4 -> 20.8 dB
    c.optim = dict(peak_lr=1e-3, warmup_steps=500, total_steps=20000, end_lr_ratio=0.05, b1=0.9,
                   b2=0.99, eps=1e-8, weight_decay=1e-4, grad_clip=1.0)
    c.run = dict(max_steps=20000, time_limit_s=0.0, log_every=50, eval_every=2000, save_every=2000,
                 keep=2, seed=0, eval_batch=64, progress=True, tensorboard=True)

    if args.get("tiny"):
        # Everything that shrinks the run for a laptop CPU sits here, in one place.
        c.model.update(ch=16, num_groups=8, num_res_blocks=1, bits=8, dtype="float32")
        c.tokens = dict(space="tiny")
        c.data.update(source="reach", image_size=32, batch_size=16, heldout_size=64, reach_episodes=32)
        c.loss.update(entropy_max_tokens=1024)
        c.optim.update(peak_lr=2e-3, warmup_steps=10, total_steps=150)
        c.run.update(max_steps=150, log_every=10, eval_every=50, save_every=50, eval_batch=64)
    for key, section, field in (("downsample", "model", "downsample"), ("bits", "model", "bits"),
                                ("ch", "model", "ch"), ("size", "data", "image_size"),
                                ("batch", "data", "batch_size")):
        if key in args:
            c[section][field] = args[key]
    if "steps" in args:
        c.optim.total_steps = c.run.max_steps = args["steps"]
        c.optim.warmup_steps = min(c.optim.warmup_steps, c.optim.total_steps // 10)
    if "minutes" in args:
        c.run.time_limit_s = 60.0 * args["minutes"]
    return c
