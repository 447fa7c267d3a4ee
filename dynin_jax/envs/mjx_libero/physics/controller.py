"""robosuite OSC_POSE end-effector controller and Panda gripper command (LIBERO's settings).

Written once against arrays (numpy or jax.numpy, picked from the inputs) so the C and MJX backends
share it. Per action (20 Hz): goal = current eef pose + scaled delta (world frame). Per physics
substep: tau = J^T [Lambda_pos (kp e_p - kd v), Lambda_ori (kp e_o - kd w)] + null-space pull to the
reset joints + gravity/Coriolis compensation, clipped to the torque limits.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .. import xp as xpl
from ..scene.robot import FINGER_OPEN, TORQUE_LIMIT


@dataclasses.dataclass(frozen=True)
class OSCConfig:
    """robosuite `controllers/config/osc_pose.json` as used by LIBERO (reference/libero_tasks.md section 4)."""
    kp: float = 150.0
    damping_ratio: float = 1.0
    output_max_pos: float = 0.05
    output_max_rot: float = 0.5
    null_kp: float = 10.0
    gripper_speed_per_action: float = 0.25   # robosuite: 0.01 per substep x 25 substeps

    @property
    def kd(self) -> float:
        return 2.0 * float(np.sqrt(self.kp)) * self.damping_ratio


def goal_from_action(action, eef_pos, eef_rot, cfg: OSCConfig = OSCConfig()):
    """action float[..., 7] in [-1, 1] -> (goal_pos [..., 3], goal_rot [..., 3, 3])."""
    xp = xpl.namespace(action, eef_pos)
    a = xp.clip(action, -1.0, 1.0)
    goal_pos = eef_pos + cfg.output_max_pos * a[..., 0:3]
    goal_rot = xpl.axis_angle_to_mat(xp, cfg.output_max_rot * a[..., 3:6]) @ eef_rot
    return goal_pos, goal_rot


def osc_torques(jac_pos, jac_rot, mass, bias, q, qd, eef_pos, eef_rot, goal_pos, goal_rot, q_null,
                cfg: OSCConfig = OSCConfig()):
    """Arm torques float[..., 7].

    jac_pos, jac_rot: [..., 3, 7] at the eef site; mass: [..., 7, 7] arm block of M; bias: [..., 7]
    (qfrc_bias); q, qd, q_null: [..., 7]; eef_pos [..., 3]; eef_rot, goal_rot [..., 3, 3].
    """
    xp = xpl.namespace(jac_pos, mass, q)
    jac = xp.concatenate([jac_pos, jac_rot], axis=-2)                      # [..., 6, 7]
    m_inv = xp.linalg.inv(mass)
    jt = lambda j: xp.swapaxes(j, -1, -2)  # noqa: E731
    ridge = 1e-6 * xp.eye(3, dtype=mass.dtype)
    lam_pos = xp.linalg.inv(jac_pos @ m_inv @ jt(jac_pos) + ridge)
    lam_rot = xp.linalg.inv(jac_rot @ m_inv @ jt(jac_rot) + ridge)
    lam_full = xp.linalg.inv(jac @ m_inv @ jt(jac) + 1e-6 * xp.eye(6, dtype=mass.dtype))
    v = (jac_pos @ qd[..., None])[..., 0]
    w = (jac_rot @ qd[..., None])[..., 0]
    force = cfg.kp * (goal_pos - eef_pos) - cfg.kd * v
    torque = cfg.kp * xpl.rotation_error(xp, goal_rot, eef_rot) - cfg.kd * w
    wrench = xp.concatenate([(lam_pos @ force[..., None])[..., 0], (lam_rot @ torque[..., None])[..., 0]], -1)
    tau = (jt(jac) @ wrench[..., None])[..., 0]
    # Null space: robosuite's nullspace_torques with joint kp 10, critically damped.
    jbar = m_inv @ jt(jac) @ lam_full                                      # [..., 7, 6]
    null = xp.eye(7, dtype=mass.dtype) - jbar @ jac
    pose = (mass @ (cfg.null_kp * (q_null - q) - 2.0 * np.sqrt(cfg.null_kp) * qd)[..., None])[..., 0]
    tau = tau + (jt(null) @ pose[..., None])[..., 0] + bias
    limit = xp.asarray(TORQUE_LIMIT, dtype=tau.dtype)
    return xp.clip(tau, -limit, limit)


def standard_from_env_actions(actions) -> np.ndarray:
    """LIBERO actions float[..., 7] (gripper in [-1, 1], +1 closes) -> the model's common interface
    (SPEC section 3: gripper absolute in [0, 1], 1 = open); motion channels unchanged."""
    a = np.array(actions, np.float32, copy=True)
    a[..., 6] = (1.0 - np.clip(a[..., 6], -1.0, 1.0)) / 2.0
    return a


def env_actions_from_standard(actions) -> np.ndarray:
    """The inverse: common-interface actions float[..., 7] (gripper in [0, 1], 1 = open) -> LIBERO actions
    (gripper 1 - 2 g in [-1, 1], +1 closes), what `Env.step` takes."""
    a = np.array(actions, np.float32, copy=True)
    a[..., 6] = 1.0 - 2.0 * np.clip(a[..., 6], 0.0, 1.0)
    return a


def gripper_update(g, action_g, substeps: int, cfg: OSCConfig = OSCConfig()):
    """One substep of robosuite's gripper command: g in [-1, 1] (+1 closed) moves toward sign(action)."""
    xp = xpl.namespace(g, action_g)
    return xp.clip(g + (cfg.gripper_speed_per_action / substeps) * xp.sign(action_g), -1.0, 1.0)


def finger_targets(g):
    """Finger position-servo targets float[..., 2] from the gripper command (g = -1 open, +1 closed)."""
    xp = xpl.namespace(g)
    f = 0.5 * FINGER_OPEN * (1.0 - g)
    return xp.stack([f, -f], axis=-1)
