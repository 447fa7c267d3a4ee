"""Online RL of the remasking schedule (paper §4.3.3, SPEC §8): whole-episode rollouts where each denoising step is
an RL step (`rollout`), PPO (`ppo`) and its training run (`train`). The controller itself (features, heads,
Plackett-Luce decisions, checkpoints) is a decode schedule and lives in `dynin_jax.inference.controller`."""
