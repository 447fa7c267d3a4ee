r"""Stage-1 continual pretraining of Dynin-Robotics on the OXE mixture (paper §4.2, SPEC §5).

Run (tiny, CPU, ~2.5 min, through the OXE path: a generated 4-source RLDS set in real OXE formats is
converted to MCAP shards under data/cache/tiny_oxe on first use and read by the Grain pipeline with
balanced rotation):
  python train.py --config configs/stage1_oxe.py:tiny --workdir runs/tiny
Run (tiny on in-memory generated trajectories, no shards; what most tests use):
  python train.py --config configs/stage1_oxe.py:tiny,data=synthetic --workdir runs/tiny_mem

Run (paper recipe, 8B, needs converted OXE MCAP shards and a multi-GPU mesh):
  python train.py --config configs/stage1_oxe.py --workdir runs/stage1_seg1
  python train.py --config configs/stage1_oxe.py:segment=2 --workdir runs/stage1_seg2 \
      --config.run.init_weights_from=runs/stage1_seg1/checkpoints

Variants (comma-separated `key=value` or names): `tiny`, `segment=1|2`, `preset=small|1b|8b`,
`data=mcap|synthetic` (tiny only; default mcap).
Shards for the full run: `python -m dynin_jax.data.convert --rlds DIR --source NAME --out data/cache/oxe_mcap`
per source; the mixture is data/stage1_mixture.json (a stand-in; swap it in data.path/pipeline.json).
Segment 1: 21.8k updates, equal loss weights. Segment 2: weights-only load, fresh optimizer and
schedule, 5.8k updates, lambda = (PO 1, WM 0.2, TU 0.05, GP 0.2).
"""

import ml_collections

from dynin_jax.io.config import check_choice, parse_variants


def get_config(arg: str = ""):
    args = parse_variants(arg, {"tiny": bool, "segment": int, "preset": str, "data": str})
    check_choice("variant segment", args.get("segment", 1), (1, 2))
    check_choice("variant data", args.get("data", "mcap"), ("mcap", "synthetic"))
    c = ml_collections.ConfigDict()

    c.model = dict(preset=args.get("preset", "8b"), dtype="bfloat16", param_dtype="float32",
                   attention_impl="cudnn", scan_layers=True, remat_policy="minimal_with_attention",
                   overrides={})
    c.tokens = dict(space="dynin_omni", num_bins=256)
    # 256 px MAGViT-v2 images -> 256 tokens; chunk H=5 x d_a=7 = 35 action tokens.
    c.layout = dict(image_tokens=256, instruction_len=64, action_len=35, tu_frames=4,
                    metadata_len=0, po_goal=False, sensor_lens=())
    c.objectives = dict(exposure={"po": 0.65, "wm": 0.20, "tu": 0.05, "gp": 0.10},
                        lambdas={"po": 1.0, "wm": 1.0, "tu": 1.0, "gp": 1.0},
                        requests_per_step=4, bin_mae_beta=0.2, mask_eps=1e-3)
    c.optim = dict(peak_lr=2e-5, warmup_steps=4000, total_steps=21800, end_lr_ratio=0.1, b1=0.9,
                   b2=0.95, eps=1e-8, weight_decay=0.01, grad_clip=1.0, accum_steps=8)
    c.data = dict(source="mcap", path="data/cache/oxe_mcap", num_episodes=0, image_size=256,
                  episode_steps=0, text_tokenizer="data/llada_tokenizer/tokenizer.json",
                  vision_tokenizer="magvitv2", patch=16, action_horizon=5, action_dim=7,
                  batch_size=32, seed=0)
    c.mesh = dict(data=1, fsdp=-1, tensor=1)
    c.run = dict(max_steps=21800, log_every=10, save_every=500, keep=3, seed=0,
                 init_weights_from="", resume_from="latest", tensorboard=True, progress=True)

    if args.get("segment", 1) == 2:
        c.objectives.lambdas = {"po": 1.0, "wm": 0.2, "tu": 0.05, "gp": 0.2}
        c.optim.total_steps = 5800
        c.run.max_steps = 5800

    if args.get("tiny"):
        # Everything that shrinks the run for a laptop CPU sits here, in one place.
        c.model.update(preset=args.get("preset", "tiny"), dtype="float32", attention_impl="xla",
                       remat_policy="none")
        c.tokens = dict(space="tiny", num_bins=32)
        c.layout.update(image_tokens=16, instruction_len=48, tu_frames=2)
        c.optim.update(peak_lr=3e-3, warmup_steps=10, total_steps=150, end_lr_ratio=0.1,
                       weight_decay=0.01, accum_steps=2)
        c.data.update(source="synthetic", path="", num_episodes=256, image_size=32, episode_steps=16,
                      text_tokenizer="byte", vision_tokenizer="color_grid", patch=8, batch_size=8)
        if args.get("data", "mcap") == "mcap":
            # same sizes, but generated RLDS (fractal, kuka, language_table, furniture_bench formats)
            # -> MCAP shards -> Grain pipeline; num_episodes > 0 asks for the generation
            c.data.update(source="mcap", path="data/cache/tiny_oxe")
        c.mesh = dict(data=-1, fsdp=1, tensor=1)
        c.run.update(max_steps=150, log_every=10, save_every=50, keep=2)
    return c
