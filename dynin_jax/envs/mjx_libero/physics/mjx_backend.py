"""MJX backend (`impl='jax'` anywhere, `impl='warp'` on CUDA with warp-lang): jit/vmap-able control steps.

JAX impl: each substep applies the controller to fresh position/velocity quantities, then runs
actuation, acceleration, constraint solve and implicitfast integration, then the position/velocity
stages for the next substep (the C backend's mj_step2/mj_step1 split). Warp has no split: the torque
is computed from the previous substep's quantities and `mjx.step` runs whole (one substep of delay);
its contacts sit in one buffer for all worlds, read per world by `readout`.
"""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from . import controller
from .readout import Readout


def load_mjx():
    """mujoco.mjx, imported on first use instead of with this module: the C backend (and every CLI printing JSON)
    then skips its ~1 s import and the two "Failed to import warp" lines it prints on stdout without warp-lang."""
    from mujoco import mjx
    return mjx


def warp_data_sizes(num_envs: int) -> dict:
    """mjx.make_data buffer sizes for impl='warp': contacts for all worlds, constraint rows per world."""
    return dict(naconmax=48 * num_envs, njmax=256)


GRAPH_MODES = ("warp", "warp_staged", "warp_staged_ex", "jax", "none")


def put_model_warp(model):
    """mjx.put_model(model, impl='warp') with the CUDA-graph mode from $DYNIN_WARP_GRAPH_MODE (default 'warp',
    MJX's own default). 'none' launches the kernels without graph capture: the way out when Warp's capture
    fails inside a process ("Warp error: unknown stream"), at some launch overhead per call."""
    name = os.environ.get("DYNIN_WARP_GRAPH_MODE", "warp").strip().lower()
    if name not in GRAPH_MODES:
        raise ValueError(f"DYNIN_WARP_GRAPH_MODE must be one of {GRAPH_MODES}, got {name!r}")
    mjx = load_mjx()
    if name == "warp":
        return mjx.put_model(model, impl="warp")
    import warp as wp  # optional extra (mujoco-mjx[warp])
    return mjx.put_model(model, impl="warp", graph_mode=getattr(wp.JaxCallableGraphMode, name.upper()))


def warp_available() -> bool:
    try:
        import warp  # noqa: F401 - optional extra: probing for it is the point
    except Exception:  # pragma: no cover - depends on the machine
        return False
    return True


class MJXPhysics:
    def __init__(self, model: mujoco.MjModel, index, sim, contact_pairs, num_envs: int, impl: str = "jax"):
        if impl not in ("jax", "warp"):
            raise ValueError(f"impl must be 'jax' or 'warp', got {impl!r}")
        if impl == "warp" and not warp_available():
            raise ValueError("impl='warp' needs warp-lang (pip install 'mujoco-mjx[warp]') and a CUDA GPU")
        self.m_host, self.idx, self.sim, self.impl, self.num_envs = model, index, sim, impl, num_envs
        self.pairs = np.asarray(contact_pairs, dtype=np.int32).reshape(-1, 2)
        kw = warp_data_sizes(num_envs) if impl == "warp" else {}
        self._mjx = load_mjx()
        self.m = put_model_warp(model) if impl == "warp" else self._mjx.put_model(model, impl=impl)
        self._data0 = self._mjx.make_data(model, impl=impl, **kw)
        self._geom_entity = jnp.asarray(index.geom_entity)
        self._arm_dof = jnp.asarray(index.arm_dof)
        self._arm_qpos = jnp.asarray(index.arm_qpos)

    # -- single-env functions (vmapped by the env) ----------------------------------------------------
    def _pos_vel(self, d):
        if self.impl == "warp":
            return self._mjx.forward(self.m, d)
        d = self._mjx.fwd_position(self.m, d)
        return self._mjx.fwd_velocity(self.m, d)

    def init_one(self, qpos, qvel):
        d = self._data0.replace(qpos=qpos.astype(self._data0.qpos.dtype), qvel=qvel.astype(self._data0.qvel.dtype))
        return self._pos_vel(d)

    def _inputs(self, d):
        idx = self.idx
        jacp, jacr = self._mjx.jac(self.m, d, d.site_xpos[idx.eef_site], idx.hand_body)     # [nv, 3] each
        jp, jr = jacp[self._arm_dof].T, jacr[self._arm_dof].T
        mass = self._full_m(d)[self._arm_dof][:, self._arm_dof]
        return (jp, jr, mass, d.qfrc_bias[self._arm_dof], d.qpos[self._arm_qpos], d.qvel[self._arm_dof],
                d.site_xpos[idx.eef_site], d.site_xmat[idx.eef_site].reshape(3, 3))

    def _full_m(self, d):
        """Dense mass matrix. Warp keeps MuJoCo's compressed row format in d._impl.M (1-D)."""
        if self.impl == "jax" or d._impl.M.ndim == 2:
            return self._mjx.full_m(self.m, d)
        mh = self.m_host
        i = np.repeat(np.arange(mh.nv), mh.M_rownnz)
        mat = jnp.zeros((mh.nv, mh.nv), d._impl.M.dtype).at[(i, mh.M_colind)].set(d._impl.M)
        return mat + jnp.tril(mat, -1).T

    def _finish_substep(self, d):
        m = self.m
        if self.impl == "warp":
            return self._mjx.step(m, d)
        d = self._mjx.fwd_actuation(m, d)
        d = self._mjx.fwd_acceleration(m, d)
        if d._impl.efc_J.size == 0:
            d = d.replace(qacc=d.qacc_smooth)
        else:
            d = self._mjx.solve(m, d)
        d = self._mjx.implicit(m, d)
        return self._pos_vel(d)

    def control_step_one(self, d, goal_pos, goal_rot, q_null, grip, grip_action, osc_cfg):
        def substep(carry, _):
            d, grip = carry
            jp, jr, mass, bias, q, qd, pos, rot = self._inputs(d)
            tau = controller.osc_torques(jp, jr, mass, bias, q, qd, pos, rot, goal_pos, goal_rot, q_null, osc_cfg)
            grip = controller.gripper_update(grip, grip_action, self.sim.substeps, osc_cfg)
            ctrl = jnp.concatenate([tau, controller.finger_targets(grip)]).astype(d.ctrl.dtype)
            return (self._finish_substep(d.replace(ctrl=ctrl)), grip), None

        (d, grip), _ = jax.lax.scan(substep, (d, grip), None, length=self.sim.substeps)
        return d, grip

    def readout_one(self, d) -> Readout:
        """Per-world readout (vmap it). Warp contacts live in buffers shared by all worlds: see `readout`."""
        touching = jnp.zeros((len(self.pairs),), dtype=bool)
        if len(self.pairs) and self.impl == "jax":
            c = d._impl.contact
            touching = self._match(c.geom, c.dist <= 0.0)
        return Readout(qpos=d.qpos, qvel=d.qvel, xpos=d.xpos, xmat=d.xmat.reshape(-1, 3, 3),
                       site_xpos=d.site_xpos, site_xmat=d.site_xmat.reshape(-1, 3, 3), touching=touching)

    def readout(self, d) -> Readout:
        """Batched readout of batched Data (not under vmap)."""
        ro = jax.vmap(self.readout_one)(d)
        if len(self.pairs) and self.impl == "warp":
            ro = ro.replace(touching=self._warp_touching(d, ro.qpos.shape[0]))
        return ro

    def _match(self, geom, ok):
        """bool[P]: some contact in `geom` [C, 2] (where ok) joins the two entities of each pair."""
        ge = self._geom_entity
        e1, e2 = ge[geom[:, 0]], ge[geom[:, 1]]
        a, b = jnp.asarray(self.pairs[:, 0])[:, None], jnp.asarray(self.pairs[:, 1])[:, None]
        return jnp.any((((e1 == a) & (e2 == b)) | ((e1 == b) & (e2 == a))) & ok, axis=1)

    def _warp_touching(self, d, n):
        """Warp: contacts of all worlds in one buffer (first `nacon` valid, `contact__worldid` tags the world)."""
        i = d._impl
        nacon = jnp.reshape(i.nacon, (-1,))[0]
        valid = (jnp.arange(i.contact__dist.shape[0]) < nacon) & (i.contact__dist <= 0.0)
        world = i.contact__worldid
        return jax.vmap(lambda w: self._match(i.contact__geom, valid & (world == w)))(jnp.arange(n))
