"""C MuJoCo backend: a batch of MjData stepped from host code (the CPU path; MJX-JAX on CPU is ~1 s/step).

The state lives outside MjData (float64[N, S] `mjSTATE_INTEGRATION` vectors), so `step` stays a
function of its inputs; the MjData objects are scratch space.
"""

from __future__ import annotations

import mujoco
import numpy as np

from . import controller
from .readout import Readout

_SPEC = mujoco.mjtState.mjSTATE_INTEGRATION


class CPhysics:
    def __init__(self, model: mujoco.MjModel, index, sim, contact_pairs: np.ndarray, num_envs: int):
        self.m, self.idx, self.sim = model, index, sim
        self.pairs = np.asarray(contact_pairs, dtype=np.int32).reshape(-1, 2)
        self.datas = [mujoco.MjData(model) for _ in range(num_envs)]
        self.state_size = mujoco.mj_stateSize(model, _SPEC)
        self._jacp = np.zeros((3, model.nv))
        self._jacr = np.zeros((3, model.nv))
        self._mfull = np.zeros((model.nv, model.nv))

    # -- state <-> MjData -------------------------------------------------------------------------
    def _load(self, phys):
        for d, s in zip(self.datas, phys):
            mujoco.mj_setState(self.m, d, s, _SPEC)

    def _save(self):
        out = np.empty((len(self.datas), self.state_size))
        for i, d in enumerate(self.datas):
            mujoco.mj_getState(self.m, d, out[i], _SPEC)
        return out

    def init_state(self, qpos, qvel=None):
        """float64[N, S] physics state from qpos [N, nq] (qvel zero unless given); ctrl holds the arm."""
        qpos = np.asarray(qpos, dtype=np.float64)
        for i, d in enumerate(self.datas):
            mujoco.mj_resetData(self.m, d)
            d.qpos[:] = qpos[i]
            if qvel is not None:
                d.qvel[:] = qvel[i]
            mujoco.mj_forward(self.m, d)
        return self._save()

    # -- stepping ---------------------------------------------------------------------------------
    def _gather(self):
        idx, n = self.idx, len(self.datas)
        jp, jr = np.empty((n, 3, 7)), np.empty((n, 3, 7))
        mass, bias = np.empty((n, 7, 7)), np.empty((n, 7))
        q, qd = np.empty((n, 7)), np.empty((n, 7))
        pos, rot = np.empty((n, 3)), np.empty((n, 3, 3))
        dof = idx.arm_dof
        for i, d in enumerate(self.datas):
            mujoco.mj_jacSite(self.m, d, self._jacp, self._jacr, idx.eef_site)
            jp[i], jr[i] = self._jacp[:, dof], self._jacr[:, dof]
            mujoco.mj_fullM(self.m, d, self._mfull)
            mass[i] = self._mfull[np.ix_(dof, dof)]
            bias[i] = d.qfrc_bias[dof]
            q[i], qd[i] = d.qpos[idx.arm_qpos], d.qvel[dof]
            pos[i], rot[i] = d.site_xpos[idx.eef_site], d.site_xmat[idx.eef_site].reshape(3, 3)
        return jp, jr, mass, bias, q, qd, pos, rot

    def control_step(self, phys, goal_pos, goal_rot, q_null, grip, grip_action, osc_cfg):
        """One 20 Hz control step (sim.substeps physics steps). Returns (phys, grip)."""
        self._load(phys)
        m = self.m
        for d in self.datas:
            mujoco.mj_step1(m, d)
        for _ in range(self.sim.substeps):
            jp, jr, mass, bias, q, qd, pos, rot = self._gather()
            tau = controller.osc_torques(jp, jr, mass, bias, q, qd, pos, rot, goal_pos, goal_rot, q_null, osc_cfg)
            grip = controller.gripper_update(grip, grip_action, self.sim.substeps, osc_cfg)
            fingers = controller.finger_targets(grip)
            for i, d in enumerate(self.datas):
                d.ctrl[:7] = tau[i]
                d.ctrl[7:9] = fingers[i]
                mujoco.mj_step2(m, d)
                mujoco.mj_step1(m, d)
        return self._save(), grip

    # -- readout ----------------------------------------------------------------------------------
    def readout(self, phys, *, loaded: bool = False) -> Readout:
        if not loaded:
            self._load(phys)
            for d in self.datas:
                mujoco.mj_fwdPosition(self.m, d)
        n, ge = len(self.datas), self.idx.geom_entity
        touching = np.zeros((n, len(self.pairs)), dtype=bool)
        for i, d in enumerate(self.datas):
            if d.ncon and len(self.pairs):
                g = d.contact.geom[: d.ncon]
                ok = d.contact.dist[: d.ncon] <= 0.0
                e1, e2 = ge[g[:, 0]][ok], ge[g[:, 1]][ok]
                a, b = self.pairs[:, 0][:, None], self.pairs[:, 1][:, None]
                touching[i] = np.any(((e1 == a) & (e2 == b)) | ((e1 == b) & (e2 == a)), axis=1)
        ds = self.datas
        return Readout(
            qpos=np.stack([d.qpos for d in ds]), qvel=np.stack([d.qvel for d in ds]),
            xpos=np.stack([d.xpos for d in ds]), xmat=np.stack([d.xmat for d in ds]).reshape(n, -1, 3, 3),
            site_xpos=np.stack([d.site_xpos for d in ds]),
            site_xmat=np.stack([d.site_xmat for d in ds]).reshape(n, -1, 3, 3),
            touching=touching)
