"""What every skill shares: the tool's reset orientation, yaw helpers, the hand's dimensions and the travel height."""

from __future__ import annotations

import numpy as np

R_DOWN = np.diag([1.0, -1.0, -1.0])        # eef orientation at the reset pose (yaw 0, pointing down)
SAFE_HEIGHT = 0.30          # eef travel height above the table/floor between far-apart points (clears fixtures)
PAD_BELOW_GRIP = 0.0154     # finger pads reach this far past the grip site


def rz(xp, yaw):
    """float[..., 3, 3] rotations about world z by yaw float[...]."""
    c, s = xp.cos(yaw), xp.sin(yaw)
    z, o = xp.zeros_like(c), xp.ones_like(c)
    return xp.stack([xp.stack([c, -s, z], -1), xp.stack([s, c, z], -1), xp.stack([z, z, o], -1)], -2)


def wrap(xp, a):
    """Angles wrapped to (-pi, pi]."""
    return xp.arctan2(xp.sin(a), xp.cos(a))


def wrap_half(xp, a):
    """Wrap to (-pi/2, pi/2]: the gripper is symmetric under a half turn."""
    return wrap(xp, 2.0 * a) / 2.0
