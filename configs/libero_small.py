r"""End-to-end LIBERO recipe on mjx_libero (issue 11): expert demos -> small LFQ vision tokenizer ->
`small` Dynin-Robotics policy with the four-objective mixture -> rollouts and offline metrics -> report.

Run (one H100, ~18 minutes for collect + tokenizer + train + evaluate: LIBERO-Spatial from 50 random-layout demos
per task, evaluated on the 50 stored initial states per task; 58.2 % goal-guided BL7 in benchmarks/RESULTS.md):
  python -m dynin_jax.recipes.libero --config configs/libero_small.py:fast --workdir runs/libero_fast
  ... :fast,train_s=1800 (more GPU time for training), :fast,suites=all (four suites), :fast,episodes=202 (200 demos)
Run (tiny, CPU, the whole recipe in a few minutes; 1 task, a few demos, a few steps; `fast,tiny`: its data path):
  python -m dynin_jax.recipes.libero --config configs/libero_small.py:tiny --workdir runs/libero_tiny
Run (one GPU; each stage resumes, so a killed command is simply run again):
  python -m dynin_jax.recipes.libero --config configs/libero_small.py --workdir runs/libero_small
  python -m dynin_jax.recipes.libero ... --stages collect,tokenizer --time-limit-s 540   # <= 10 min calls

Variants (comma-separated): `tiny`; `fast` (above); `train_s=N` (seconds of policy training, the cosine horizon
fitted to them); `quick` (sized for one GPU machine hold of ~25 min: 24 demos per task, 1.5k
updates, the two BL7 compositions at 12 rollouts per task); `tokenizer=lfq|color_grid` (tiny default color_grid,
full lfq); `suites=all|spatial+object|...` (`all` = every suite mjx_libero registers when the recipe runs);
`tasks=0+3` (task indices per suite); `tok_downsample=8|16` (LFQ downsampling: 256 or 64 image tokens per
128 px frame); `tok_seconds=N` (tokenizer training wall budget); `sim=c|warp|hybrid` (for GPU machines without
OpenGL: warp = MJX-Warp physics + batch renderer in this process; hybrid = C MuJoCo in one process per core posed
into the MJX-Warp renderer); `episodes=N` (demos per task incl. held-out); `steps=N` (policy updates);
`eval_episodes=N` (rollouts per task for every setting). Ablations (issue 11 item 3):
`ablation=po_only` (Policy-only Stage-2 mixture: a new model, use its own --workdir),
`ablation=no_cache` (adds BL7 rollouts without context reuse), `ablation=tau_sweep` (adds a BL7
threshold sweep); the last two reuse a trained workdir (its earlier stages are skipped).

Paper settings (§4.3 Stage 2, Table objective_ablation / auxiliary_loss_sensitivity / action bins):
exposure PO:WM:TU:GP = 0.65:0.20:0.05:0.10, lambda = (1, 1, 1, 1) (alpha = 1, the best row), no
expected-bin MAE auxiliary in Stage 2 (beta = 0), action chunk H = 5 x d_a = 7 = 35 tokens,
B_A = 32 (the paper's Stage-2 choice; its LIBERO B_A is not stated), action statistics recomputed from
the demos (one `mjx_libero` source: per-suite q01/q99 would need a source name at evaluation time).
Open in the paper, chosen here: training from scratch (no Stage-1 checkpoint at `small`), so AdamW
peak 3e-4 with 1k warm-up instead of 2e-5; PO goal dropout 0.25 so one checkpoint serves both the
action-only (a) and goal-guided (c) compositions; the agentview camera only (Policy.act takes one
image); 45 training + 5 held-out demos per task, from random layouts (`collect.init='random'`; 'fixed' starts
them from the stored states the evaluation uses).
"""

import os

import ml_collections

from dynin_jax.io.config import check_choice, parse_variants

EXPOSURE = {"po": 0.65, "wm": 0.20, "tu": 0.05, "gp": 0.10}
LAMBDAS = {"po": 1.0, "wm": 1.0, "tu": 1.0, "gp": 1.0}
TAU_SWEEP = (0.5, 0.7, 0.8, 0.9, 0.95, 0.99)


def _setting(composition, decode, episodes=None, **extra):
    """One rollout evaluation: composition (inference/compose.py), decode preset (DecodeSettings.preset)."""
    name = f"{composition}__{decode}" + "".join(f"__{k}{v}" for k, v in sorted(extra.items()))
    return dict(name=name, composition=composition, decode=decode, episodes=episodes, **extra)


def get_config(arg: str = ""):
    args = parse_variants(arg, {"tiny": bool, "quick": bool, "fast": bool, "tokenizer": str, "suites": str, "tasks": str,
                                "episodes": int, "steps": int, "ablation": str, "eval_episodes": int, "sim": str,
                                "tok_downsample": int, "tok_seconds": float, "train_s": float})
    check_choice("variant sim", args.get("sim", "c"), ("c", "warp", "hybrid"))
    check_choice("variant tokenizer", args.get("tokenizer", "lfq"), ("lfq", "color_grid"))
    check_choice("variant tok_downsample", args.get("tok_downsample", 8), (8, 16))
    check_choice("variant ablation", args.get("ablation", ""), ("", "po_only", "no_cache", "tau_sweep"))
    tiny = bool(args.get("tiny"))
    c = ml_collections.ConfigDict()
    c.name = "libero_small" + ("_tiny" if tiny else "")
    c.suites = args.get("suites", "all")  # "all" | "spatial+object" | ... (tasks.SUITE_ALIASES names)

    # ---- collect: scripted experts -> MCAP shards (envs/mjx_libero/collect.py, data/demo_shards.py) ----
    # init='random': demos from fresh layouts (seeds disjoint from the stored states the evaluation starts from)
    c.collect = dict(episodes_per_task=50, heldout_per_task=5, tasks="", num_envs=10, image_size=128,
                     backend="c", impl="jax", renderer="auto", only_success=True, workers=0, source="mjx_libero",
                     init="random")

    # ---- vision tokenizer: configs/tokenizer_mjx.py's small LFQ, trained on the demo renders ----
    c.tokenizer = dict(
        kind=args.get("tokenizer", "color_grid" if tiny else "lfq"), patch=8, max_frames=40000,
        frame_stride=2, heldout_frames=256, token_cache=True,  # training frames tokenized once (lfq)
        config=dict(
            kind="tokenizer",
            model=dict(preset="small", downsample=8, ch=64, bits=13, num_res_blocks=2, num_groups=32,
                       dtype="bfloat16", overrides={}),
            tokens=dict(space="dynin_omni"),
            data=dict(source="mjx_libero_demos", image_size=128, batch_size=32, heldout_size=256, seed=0,
                      reach_episodes=1),
            loss=dict(l1=1.0, l2=1.0, commit=0.02, entropy=0.1, entropy_mode="codebook",
                      entropy_max_tokens=4096, entropy_temperature=1.0),
            optim=dict(peak_lr=1e-3, warmup_steps=500, total_steps=20000, end_lr_ratio=0.05, b1=0.9,
                       b2=0.99, eps=1e-8, weight_decay=1e-4, grad_clip=1.0),
            run=dict(max_steps=20000, time_limit_s=540.0, log_every=50, eval_every=2000, save_every=1000,
                     keep=2, seed=0, eval_batch=64, progress=True, tensorboard=False)))

    # ---- policy: a train.py config (data.path / data.vision_tokenizer are filled in by the recipe) ----
    c.train = dict(
        model=dict(preset="small", dtype="bfloat16", param_dtype="float32", attention_impl="cudnn",
                   scan_layers=True, remat_policy="none", overrides={}),
        tokens=dict(space="dynin_omni", num_bins=32),
        # 128 px, x8 LFQ -> 256 tokens; instructions are bytes (<= 88 for the direct track)
        layout=dict(image_tokens=256, instruction_len=128, action_len=35, tu_frames=4, metadata_len=0,
                    po_goal=True, sensor_lens=[]),
        objectives=dict(exposure=dict(EXPOSURE), lambdas=dict(LAMBDAS), requests_per_step=4,
                        bin_mae_beta=0.0, mask_eps=1e-3, po_goal_dropout=0.25),
        optim=dict(peak_lr=3e-4, warmup_steps=1000, total_steps=20000, end_lr_ratio=0.1, b1=0.9, b2=0.95,
                   eps=1e-8, weight_decay=0.01, grad_clip=1.0, accum_steps=1),
        data=dict(source="mcap", path="", num_episodes=0, image_size=128, episode_steps=0,
                  text_tokenizer="byte", vision_tokenizer="", patch=8, action_horizon=5, action_dim=7,
                  batch_size=32, seed=0),
        mesh=dict(data=-1, fsdp=1, tensor=1),
        run=dict(max_steps=20000, log_every=50, save_every=1000, keep=2, seed=0, init_weights_from="",
                 resume_from="latest", time_limit_s=0.0, tensorboard=False, progress=True))
    # data/pipeline.json options of the demo shard root (train/data_feed.py PIPELINE_DEFAULTS)
    c.pipeline = dict(cameras=["primary"], num_groups=8, threads=8, prefetch=4, augment=False, ranks_per_process=None)

    # ---- evaluate: rollouts through dynin_jax.eval.run_evaluation + offline metrics on held-out demos ----
    settings = [_setting(comp, dec, episodes=None if (comp, dec) == ("goal_guided", "bl7") else 20)
                for comp in ("goal_guided", "action_only") for dec in ("base", "bl7", "bl35")]
    c.evaluate = dict(
        settings=settings, episodes=50, num_envs=50, envs_per_task=None, backend="c", impl="jax", renderer="auto",
        videos=2,
        instructions="direct",
        execute_steps=5, tau=0.9, workers=8, worker_kind="process",  # C MuJoCo in 8 processes
        offline=dict(samples_per_episode=4, batch=32, decodes=["base", "bl7", "bl35"], no_cache=True,
                     compositions=["action_only", "goal_guided"], image_metrics=True))
    c.report = dict(title="LIBERO on mjx_libero: `small` Dynin-Robotics policy")

    if tiny:
        # Everything that shrinks the recipe for a laptop CPU sits here, in one place.
        c.suites = args.get("suites", "spatial")
        c.collect.update(episodes_per_task=3, heldout_per_task=1, tasks="0", num_envs=3, image_size=32,
                         workers=1)
        c.tokenizer.update(max_frames=2000, frame_stride=1, heldout_frames=32)
        c.tokenizer.config.model.update(ch=16, num_groups=8, num_res_blocks=1, bits=8, dtype="float32")
        c.tokenizer.config.tokens = dict(space="tiny")
        c.tokenizer.config.data.update(image_size=32, batch_size=8, heldout_size=32)
        c.tokenizer.config.loss.update(entropy_max_tokens=1024)
        c.tokenizer.config.optim.update(peak_lr=2e-3, warmup_steps=2, total_steps=20)
        c.tokenizer.config.run.update(max_steps=20, time_limit_s=0.0, log_every=5, eval_every=20,
                                      save_every=20, eval_batch=32, progress=False)
        c.train.model.update(preset="tiny", dtype="float32", attention_impl="xla", remat_policy="none")
        c.train.tokens = dict(space="tiny", num_bins=32)
        c.train.layout.update(image_tokens=16, instruction_len=96, tu_frames=2)
        c.train.optim.update(peak_lr=3e-3, warmup_steps=2, total_steps=8, accum_steps=1)
        c.train.data.update(image_size=32, batch_size=8)
        c.train.run.update(max_steps=8, log_every=2, save_every=4, progress=False)
        c.pipeline.update(num_groups=2, threads=0, prefetch=1, ranks_per_process=1)  # 8 fake CPU devices in tests
        c.evaluate.update(settings=[_setting("action_only", "bl7"), _setting("goal_guided", "bl7")],
                          episodes=1, num_envs=1, videos=1, workers=1, worker_kind="thread")
        c.evaluate.offline.update(samples_per_episode=2, batch=8, decodes=["bl7"], no_cache=False)

    if args.get("quick") and not tiny:
        # One GPU inside one ~30-minute machine hold (the workdir does not outlive it). Measured on an H200
        # with sim=hybrid, all four suites (docs/results.md): collect 343 s, tokenizer 176 s, 4.6 updates/s
        # plus ~100 s init/compile/saves. 24 demos per task (22 + 2 held out), a 150-second tokenizer, 1.5k
        # policy updates, the two BL7 compositions at 12 rollouts per task. Expect lower success than the default.
        c.collect.update(episodes_per_task=24, heldout_per_task=2, num_envs=8)
        c.tokenizer.update(max_frames=20000)
        c.tokenizer.config.run.update(time_limit_s=150.0)
        c.train.optim.update(total_steps=1500, warmup_steps=150)
        c.train.run.update(max_steps=1500, save_every=500)
        c.evaluate.update(episodes=12)
        c.evaluate.settings = [dict(s, episodes=None) for s in c.evaluate.settings if s["decode"] == "bl7"]
        c.evaluate.offline.update(samples_per_episode=2, decodes=["bl7"], no_cache=False)
    if args.get("fast"):
        # The one-GPU LIBERO result (issue 31): <= 20 minutes of wall time for collect + tokenizer + train +
        # evaluate on one H100. Demos from fresh layouts (init='random', 50 training + 2 held-out per task);
        # evaluation from the 50 stored states per task, which no demo started from. The policy is trained
        # from scratch, so it uses the compact token space (9344 ids: 37M parameters at `base` instead of
        # 306M at `small` with the Dynin-Omni vocabulary), sees the robot state as a proprio window, reads its
        # examples from accelerator memory (data.feed='device') and fits its cosine horizon to 540 s of
        # training (run.fit_steps_to_s: 4 checkpoints, the success-versus-updates curve).
        c.name = "libero_fast" + ("_tiny" if tiny else "")
        c.report = dict(title="LIBERO on mjx_libero: Dynin-Robotics from scratch in 20 minutes on one GPU "
                              "(`fast` recipe)")
        c.train.data.update(feed="device", proprio_bins=32 if tiny else 256)
        c.train.layout.sensor_lens = [8]  # LIBERO proprio: eef pos (3), eef axis-angle (3), fingers (2)
        c.evaluate.offline.update(samples_per_episode=2, decodes=["bl7"], no_cache=False)
        if tiny:  # the curve's path too: an earlier checkpoint (of the two a tiny run keeps)
            c.evaluate.settings = list(c.evaluate.settings) + [_setting("goal_guided", "bl7", checkpoint=0)]
        else:
            c.suites = args.get("suites", "spatial")
            c.collect.update(episodes_per_task=52, heldout_per_task=2, num_envs=13)
            c.tokenizer.update(max_frames=30000)
            c.tokenizer.config.model.downsample = 16
            c.tokenizer.patch = 16
            c.tokenizer.config.run.update(time_limit_s=150.0)
            c.train.model.update(preset="base", scan_layers=False)
            c.train.tokens = dict(space="compact", num_bins=32)
            c.tokenizer.config.tokens = dict(space="compact")
            c.train.layout.update(image_tokens=64, instruction_len=96)  # instructions <= 88 bytes + BOS, EOS
            c.train.data.update(batch_size=64)
            c.train.optim.update(peak_lr=5e-4, warmup_steps=300, total_steps=20000)
            c.train.run.update(max_steps=20000, fit_steps_to_s=540.0, keep=5, log_every=100)
            # 10 lanes of 10 envs (one task each, slots refilled from the task's next stored state), one C MuJoCo
            # process each: every task in flight at once, the policy queried for all 100 envs together
            c.evaluate.update(episodes=50, num_envs=100, envs_per_task=10, workers=10)
            c.evaluate.settings = [_setting("goal_guided", "bl7"), _setting("action_only", "bl7")] + [
                _setting("goal_guided", "bl7", episodes=10, checkpoint=k) for k in (0, 1, 2)]
    sim = args.get("sim", "c")
    if sim == "warp":
        # GPU machines without an OpenGL context (no EGL/OSMesa): MJX-Warp physics and its batch renderer for
        # the demos and the rollouts, in this process (the envs live on the accelerator next to the policy);
        # 40 tasks in flight with 12 slots each, refilled as episodes end.
        c.collect.update(backend="mjx", impl="warp", workers=4)
        c.evaluate.update(backend="mjx", impl="warp", workers=4, worker_kind="thread", num_envs=480,
                          envs_per_task=12)
    elif sim == "hybrid":
        # GPU machines without OpenGL, physics on the host: C MuJoCo in one worker process per core, each
        # posing its scenes into the MJX-Warp renderer on the GPU (demos, rollouts and the policy all see that
        # renderer). Task setup and stepping run in parallel; an MJX-Warp step would cost the same 15-25 ms
        # for 12 envs as for 4096 (benchmarks/RESULTS.md), and tasks cannot share a batch.
        n = max(1, (os.cpu_count() or 2) - 2)
        c.collect.update(backend="c", renderer="warp", workers=n)
        c.evaluate.update(backend="c", renderer="warp", workers=n, worker_kind="process", num_envs=480,
                          envs_per_task=12)
    if "tasks" in args:
        c.collect.tasks = str(args["tasks"]).replace("+", ",")
    if "episodes" in args:
        n = args["episodes"]
        c.collect.episodes_per_task = n
        c.collect.heldout_per_task = min(c.collect.heldout_per_task, max(n - 1, 0))
    if sim in ("warp", "hybrid"):  # one batch per task: one render call per step for all of its episodes
        c.collect.num_envs = c.collect.episodes_per_task
    if "steps" in args:
        n = args["steps"]
        c.train.optim.total_steps = c.train.run.max_steps = n
        c.train.optim.warmup_steps = min(c.train.optim.warmup_steps, max(n // 10, 1))
    if "eval_episodes" in args:  # every rollout setting at N episodes per task
        n = args["eval_episodes"]
        c.evaluate.episodes = n
        c.evaluate.settings = [dict(s, episodes=None) for s in c.evaluate.settings]
    if "tok_downsample" in args:
        # x16: 64 tokens per 128 px frame instead of 256, so every layout is ~2.3x shorter (30.5 dB held-out
        # after 300 s on an H100, benchmarks/RESULTS.md issue 4); the colour-grid stand-in follows with patch 16
        ds = args["tok_downsample"]
        size = int(c.train.data.image_size)
        c.tokenizer.config.model.downsample = ds
        c.tokenizer.patch = ds
        c.train.layout.image_tokens = (size // ds) ** 2
    if "tok_seconds" in args:  # tokenizer training budget (wall clock, compilation included)
        c.tokenizer.config.run.time_limit_s = args["tok_seconds"]
    if "train_s" in args:  # the policy's training time: its cosine horizon is fitted to it (run.fit_steps_to_s)
        c.train.run.fit_steps_to_s = args["train_s"]
        c.train.optim.warmup_steps = max(c.train.optim.warmup_steps, 25)
        c.train.run.keep = max(c.train.run.keep, 5)

    ablation = args.get("ablation", "")
    if ablation == "po_only":  # paper Table objective_ablation, first row: Policy-only Stage 2
        c.name += "_po_only"
        c.train.objectives.exposure = {"po": 1.0}  # assignment: ConfigDict.update would merge the dicts
        c.train.objectives.lambdas = {"po": 1.0}
        c.train.objectives.po_goal_dropout = 0.0
        c.train.layout.po_goal = False
        c.evaluate.settings = [s for s in c.evaluate.settings if s["composition"] == "action_only"]
        c.evaluate.offline.compositions = ["action_only"]
        c.evaluate.offline.image_metrics = False
    elif ablation == "no_cache":  # context reuse off (DecodeSettings.cache='none'), same checkpoint
        c.evaluate.settings = list(c.evaluate.settings) + [
            _setting(s["composition"], s["decode"], episodes=s["episodes"], cache="none")
            for s in c.evaluate.settings if s["decode"] == "bl7"]
    elif ablation == "tau_sweep":  # BL7 threshold sweep (paper Table dinfer_control_tradeoff axis)
        c.evaluate.settings = list(c.evaluate.settings) + [
            _setting("goal_guided", "bl7", episodes=None if tiny else 20, tau=t)
            for t in TAU_SWEEP if t != 0.9]
    c.ablation = ablation
    return c
