"""Online RL of the remasking schedule (paper §4.3.3, SPEC §8): the count-and-position controller
(`controller`), whole-episode rollouts where each denoising step is an RL step (`rollout`), PPO
(`ppo`) and the training run behind `python train.py --config configs/rl_remask.py` (`train`)."""

from dynin_jax.rl.controller import Controller, ControllerConfig, ControllerSchedule, init_params, load_controller

__all__ = ["Controller", "ControllerConfig", "ControllerSchedule", "init_params", "load_controller"]
