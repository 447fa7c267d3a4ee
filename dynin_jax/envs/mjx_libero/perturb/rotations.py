"""Rotation helpers of the camera and light perturbations (numpy, quaternions w x y z), and the perturbed camera pose."""

from __future__ import annotations

import math

import mujoco
import numpy as np

from .spec import CAMERA_PIVOT


def rot_x(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rot_z(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def quat_to_mat(q):
    w, x, y, z = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def mat_to_quat(m):
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, np.asarray(m, np.float64).reshape(-1))
    return q


def axis_angle_to_mat(axis, angle):
    """3x3 rotation by `angle` (radians) about the unit vector `axis`."""
    q = np.empty(4)
    mujoco.mju_axisAngle2Quat(q, np.asarray(axis, np.float64), angle)
    return quat_to_mat(q)


def camera_pose(pos, quat, azimuth_deg, elevation_deg, scale, roll_deg, tilt_deg, pivot=CAMERA_PIVOT):
    """Perturbed world camera pose (pos float[3], quat w x y z float[4]).

    Elevation raises the camera about the y-parallel axis through the pivot (for a camera on the +x side),
    azimuth orbits it about the world z axis through the pivot, the pivot distance is scaled, then the camera
    is rolled about its optical axis (local z) and tilted about its local y axis.
    """
    g = rot_z(math.radians(azimuth_deg)) @ rot_y(-math.radians(elevation_deg))
    p = pivot + scale * (g @ (np.asarray(pos, np.float64) - pivot))
    r = g @ quat_to_mat(quat) @ rot_z(math.radians(roll_deg)) @ rot_y(math.radians(tilt_deg))
    return p, mat_to_quat(r)
