"""Functional batched LIBERO environment.

    env = make('libero_spatial/0', num_envs=N, backend='c' | 'mjx')
    state = env.reset(keys)                                   # keys: PRNG keys [N] (or one key)
    state, obs, reward, done, info = env.step(state, actions) # actions float32 [N, 7]

Actions follow LIBERO: [dx, dy, dz, droll, dpitch, dyaw, gripper] in [-1, 1] (OSC_POSE deltas scaled to
5 cm / 0.5 rad in the world frame; gripper > 0 closes, < 0 opens). backend='c' steps C MuJoCo from host
code (the CPU path); backend='mjx' jit-compiles MJX (`impl='jax'`, or `'warp'` on CUDA) under vmap.
Static shapes throughout; `done` is sticky; reward is 1.0 at the first step whose goal holds.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from . import render
from . import xp as xpl
from .perturb.perturber import Perturber
from .perturb.spec import parse_perturb
from .perturb.textures import augment_xml
from .physics import controller
from .physics.c_backend import CPhysics
from .physics.mjx_backend import MJXPhysics, load_mjx
from .physics.readout import Readout
from .scene import assembly
from .scene.layout import make_sampler
from .tasks import init_states, instructions, predicates
from .tasks.spec import TaskSpec
from .tasks.suites import get_task

BACKENDS = ("c", "mjx")
INIT_MODES = ("fixed", "random")


@flax.struct.dataclass
class EnvState:
    """physics: float64[N, S] (C backend) or batched mjx.Data; ro: Readout after the last step."""
    physics: Any
    ro: Readout
    grip: Any          # float[N] gripper command in [-1, 1] (+1 closed)
    q_null: Any        # float[N, 7] joints at reset (OSC null-space target)
    t: Any             # int32[N] control steps since reset
    done: Any          # bool[N]
    success: Any       # bool[N]
    init_id: Any       # int32[N] index of the fixed initial state (-1 for random layouts)
    pert: Any = None   # per-env perturbation draws (dict of [N, ...] arrays; perturb.Perturber.draw), or None


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    backend: str = "c"
    impl: str = "jax"
    sim: assembly.SimConfig = assembly.SimConfig()
    osc: controller.OSCConfig = controller.OSCConfig()
    init: str = "fixed"                 # 'fixed': LIBERO-style 50 stored states; 'random': fresh layout
    cameras: tuple = ()                 # subset of assembly.CAMERAS rendered into obs every step
    image_size: Any = 128
    image_convention: str = "libero"
    renderer: str = "auto"              # 'cpu' | 'warp' | 'auto' (warp when impl='warp'); backend c + warp:
                                        # C physics posed into the MJX-Warp renderer (GPU without OpenGL)
    settle_steps: int = 10              # no-op steps after a random layout (LIBERO's num_steps_wait)
    perturb: Any = None                 # perturb.Perturbation (or 'camera=2,light=1'); None = LIBERO as is


class Env:
    def __init__(self, task: TaskSpec, num_envs: int, cfg: EnvConfig):
        if cfg.backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {cfg.backend!r}")
        if cfg.init not in INIT_MODES:
            raise ValueError(f"init must be one of {INIT_MODES}, got {cfg.init!r}")
        if not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive int, got {num_envs!r}")
        for c in cfg.cameras:
            if c not in assembly.CAMERAS:
                raise ValueError(f"unknown camera {c!r}; available: {assembly.CAMERAS}")
        if cfg.renderer not in render.RENDERERS:
            raise ValueError(f"renderer must be 'auto', 'cpu' or 'warp', got {cfg.renderer!r}")
        if cfg.cameras:
            render.check_size(cfg.image_size)
        pert = parse_perturb(cfg.perturb) if cfg.perturb is not None else None
        pert = pert if pert else None
        cfg = dataclasses.replace(cfg, perturb=pert)
        self.task, self.num_envs, self.cfg = task, int(num_envs), cfg
        self.max_steps = task.max_steps
        if pert is not None and pert.background:
            self.model, self.index = _compile_with_backgrounds(task, cfg.sim)
        else:
            self.model, self.index = assembly.compile_task(task, cfg.sim)
        self._perturber = Perturber(pert, task, self.model, self.index) if pert is not None else None
        self.instruction = self.instruction_for()
        res = predicates.Resolver(task, self.model, self.index)
        self._goal = predicates.compile_goal(task.goal, res)
        self.contact_pairs = np.array(res.pairs, dtype=np.int32).reshape(-1, 2)
        self._sample = make_sampler(task, self.model, self.index)
        self._fixed = None
        if cfg.backend == "c":
            self.physics = CPhysics(self.model, self.index, cfg.sim, self.contact_pairs, self.num_envs)
        else:
            self.physics = MJXPhysics(self.model, self.index, cfg.sim, self.contact_pairs, self.num_envs, cfg.impl)
        self._renderer = None
        if cfg.cameras:
            use_warp = cfg.renderer == "warp" or (cfg.renderer == "auto" and cfg.backend == "mjx" and cfg.impl == "warp")
            if use_warp:
                visual = [f for f in ("camera", "light", "background") if pert is not None and getattr(pert, f)]
                if visual:
                    raise NotImplementedError(
                        f"perturbation families {visual} are applied by the CPU renderer only (per-env model "
                        f"overrides); use renderer='cpu' with the MJX backend, or drop them")
                if cfg.backend == "c":  # C physics, frames from the MJX-Warp renderer posed by qpos
                    self._renderer = render.WarpStateRenderer(self.model, cfg.cameras, cfg.image_size,
                                                              self.num_envs, cfg.image_convention)
                else:
                    self._renderer = render.WarpBatchRenderer(self.model, cfg.cameras, cfg.image_size,
                                                              self.num_envs, cfg.image_convention)
            else:
                self._renderer = render.CPURenderer(self.model, cfg.cameras, cfg.image_size, cfg.image_convention)
        self._sample_batch = jax.jit(jax.vmap(self._sample))
        if cfg.backend == "mjx":
            p = self.physics
            self._mjx_init = jax.jit(jax.vmap(p.init_one))
            self._mjx_step = jax.jit(self._step_mjx)

    # -- instructions -------------------------------------------------------------------------------
    def instruction_for(self, track: str | None = None) -> str:
        """track None: the env's instruction (the eval prompt, or its language-perturbed rewrite, variant 0);
        else the instruction track 'direct' | 'commonsense' | 'indirect' (instructions.TRACKS)."""
        if track is not None:
            return instructions.get(self.task, track)
        if self._perturber is None:
            return self.task.instruction
        return self._perturber.instruction(None, 0)

    def instructions(self, state: EnvState) -> list:
        """Per-env instructions (language perturbation variants drawn from the reset keys)."""
        if self._perturber is None:
            return [self.instruction] * self.num_envs
        return [self._perturber.instruction(state.pert, i) for i in range(self.num_envs)]

    # -- initial states -----------------------------------------------------------------------------
    @property
    def fixed_init_qpos(self) -> np.ndarray:
        """float32 [50, nq]: the task's stored initial states (settled)."""
        if self._fixed is None:
            self._fixed = init_states.load(self.task, self.model.nq)
        return self._fixed

    def _keys(self, keys):
        keys = jnp.asarray(keys) if not isinstance(keys, jax.Array) else keys
        if jnp.issubdtype(keys.dtype, jax.dtypes.prng_key):
            keys = keys if keys.ndim else jax.random.split(keys, self.num_envs)
        elif keys.ndim == 1 and keys.shape[0] == 2:       # one raw uint32 key
            keys = jax.random.split(keys, self.num_envs)
        if keys.shape[0] != self.num_envs:
            raise ValueError(f"reset got {keys.shape[0]} keys for num_envs={self.num_envs}")
        return keys

    def reset(self, keys, init_ids=None) -> EnvState:
        """keys: [N] PRNG keys (or one key, split N ways). init_ids: int[N] picks stored states directly
        (LIBERO protocol: trial i starts from state i); otherwise 'fixed' mode draws ids from the keys."""
        keys = self._keys(keys)
        n = self.num_envs
        if self.cfg.init == "fixed" or init_ids is not None:
            table = self.fixed_init_qpos
            if init_ids is None:
                ids = np.asarray(jax.vmap(lambda k: jax.random.randint(k, (), 0, table.shape[0]))(keys))
            else:
                ids = np.asarray(init_ids, dtype=np.int32).reshape(-1)
                if ids.shape != (n,) or ids.min() < 0 or ids.max() >= table.shape[0]:
                    raise ValueError(f"init_ids must be {n} ints in [0, {table.shape[0]}), got {init_ids!r}")
            qpos = table[ids]
            settle = 0
        else:
            ids = np.full((n,), -1, np.int32)
            qpos = np.asarray(self._sample_batch(keys))
            settle = self.cfg.settle_steps
        qpos = qpos.astype(np.float64)
        pert = None
        if self._perturber is not None:
            pert = self._perturber.draw(keys)
            qpos = self._perturber.apply_qpos(qpos, pert)
            if self._perturber.needs_settle:
                settle = max(settle, self.cfg.settle_steps)
        q_null = qpos[:, self.index.arm_qpos]
        grip = -np.ones((n,))
        if self.cfg.backend == "c":
            phys = self.physics.init_state(qpos)
            ro = self.physics.readout(phys, loaded=True)
        else:
            phys = self._mjx_init(jnp.asarray(qpos), jnp.zeros((n, self.model.nv)))
            ro = jax.jit(self.physics.readout)(phys)
        xpn = np if self.cfg.backend == "c" else jnp
        state = EnvState(physics=phys, ro=ro, grip=xpn.asarray(grip), q_null=xpn.asarray(q_null),
                         t=xpn.zeros((n,), xpn.int32), done=xpn.zeros((n,), bool), success=xpn.zeros((n,), bool),
                         init_id=xpn.asarray(ids), pert=pert)
        if settle:
            wait = np.zeros((n, 7), np.float32)
            wait[:, 6] = -1.0
            for _ in range(settle):
                state, *_ = self._step(state, xpn.asarray(wait), render_obs=False)
            state = state.replace(t=xpn.zeros((n,), xpn.int32), done=xpn.zeros((n,), bool),
                                  success=xpn.zeros((n,), bool),
                                  q_null=state.ro.qpos[:, self.index.arm_qpos])
        return state

    def reset_slots(self, state: EnvState, keys, init_ids, mask) -> EnvState:
        """Restarts the envs where mask (bool[N]) is set, keeping the others' state as it is.

        keys/init_ids as in `reset`, one per env (the rows outside the mask are not used, but must be valid).
        Row j of the result is row j of `reset(keys, init_ids)` where mask[j], else row j of `state`: physics,
        readout (so renders and predicates see the fresh scene), gripper, t/done/success, init_id and the
        perturbation draws. Static shapes: the whole batch is reset and merged (numpy on the C backend,
        one jitted jnp.where over the pytree on MJX), so the cost is that of one `reset`."""
        mask = np.asarray(mask, bool).reshape(-1)
        if mask.shape != (self.num_envs,):
            raise ValueError(f"mask must be bool[{self.num_envs}], got shape {mask.shape}")
        if not mask.any():
            return state
        fresh = self.reset(keys, init_ids=init_ids)
        if mask.all():
            return fresh
        if self.cfg.backend == "c":
            return xpl.merge_rows(mask, fresh, state)
        if getattr(self, "_mjx_merge", None) is None:
            self._mjx_merge = jax.jit(xpl.merge_rows)
        pert = None if fresh.pert is None else xpl.merge_rows(mask, fresh.pert, state.pert)  # host draws
        merged = self._mjx_merge(jnp.asarray(mask), fresh.replace(pert=None), state.replace(pert=None))
        return merged.replace(pert=pert)

    # -- stepping -------------------------------------------------------------------------------------
    def _check_actions(self, actions):
        shape = getattr(actions, "shape", None)
        if shape is None or tuple(shape) != (self.num_envs, 7):
            raise ValueError(f"actions must be float32[{self.num_envs}, 7] (dx, dy, dz, droll, dpitch, dyaw, "
                             f"gripper), got shape {None if shape is None else tuple(shape)}")
        if not isinstance(actions, jax.core.Tracer):
            a = np.asarray(actions)
            if not np.all(np.isfinite(a)):
                bad = np.argwhere(~np.isfinite(a))[0].tolist()
                raise ValueError(f"actions contain NaN/inf at [env, dim]={bad}")

    def step(self, state: EnvState, actions, render: bool = True):
        """-> (state, obs, reward float32[N], done bool[N], info dict). render=False leaves the camera
        images out of obs (proprio only) for steps whose images nobody looks at."""
        self._check_actions(actions)
        return self._step(state, actions, render_obs=render)

    def _step(self, state, actions, render_obs):
        if self.cfg.backend == "c":
            state, reward = self._step_c(state, np.asarray(actions, np.float64))
            obs = self.proprio(state.ro)
        else:
            state, reward, obs = self._mjx_step(state, jnp.asarray(actions, jnp.float32))
        if render_obs and self._renderer is not None:
            obs.update(self.render(state))
        info = {"success": state.success, "t": state.t, "truncated": state.done & ~state.success}
        return state, obs, reward, state.done, info

    def _advance(self, state, ro, phys, grip, xp):
        success = self._goal(ro) | state.success
        reward = (success & ~state.success & ~state.done).astype(xp.float32)
        t = state.t + xp.where(state.done, 0, 1).astype(xp.int32)
        done = state.done | success | (t >= self.max_steps)
        return state.replace(physics=phys, ro=ro, grip=grip, t=t, done=done, success=success), reward

    def _goal_from(self, state, actions):
        eef = self.index.eef_site
        return controller.goal_from_action(actions, state.ro.site_xpos[:, eef], state.ro.site_xmat[:, eef],
                                           self.cfg.osc)

    def _step_c(self, state, actions):
        goal_pos, goal_rot = self._goal_from(state, actions)
        phys, grip = self.physics.control_step(state.physics, goal_pos, goal_rot, state.q_null, state.grip,
                                               actions[:, 6], self.cfg.osc)
        ro = self.physics.readout(phys, loaded=True)
        return self._advance(state, ro, phys, grip, np)

    def _step_mjx(self, state, actions):
        goal_pos, goal_rot = self._goal_from(state, actions)
        step = functools.partial(self.physics.control_step_one, osc_cfg=self.cfg.osc)
        phys, grip = jax.vmap(step)(state.physics, goal_pos, goal_rot, state.q_null, state.grip, actions[:, 6])
        ro = self.physics.readout(phys)
        state, reward = self._advance(state, ro, phys, grip, jnp)
        return state, reward, self.proprio(ro)

    # -- observations ---------------------------------------------------------------------------------
    def proprio(self, ro: Readout) -> dict:
        """LIBERO observation keys (robosuite conventions: eef quat is x, y, z, w)."""
        xp = xpl.namespace(ro.site_xpos)
        eef = self.index.eef_site
        pos = ro.site_xpos[:, eef]
        q_wxyz = xpl.mat_to_quat(xp, ro.site_xmat[:, eef])
        aa = xpl.quat_to_axis_angle(xp, q_wxyz)
        fingers = ro.qpos[:, self.index.finger_qpos]
        state = xp.concatenate([pos, aa, fingers], axis=-1).astype(xp.float32)
        return {"robot0_eef_pos": pos.astype(xp.float32),
                "robot0_eef_quat": xp.concatenate([q_wxyz[:, 1:], q_wxyz[:, :1]], -1).astype(xp.float32),
                "robot0_gripper_qpos": fingers.astype(xp.float32),
                "robot0_joint_pos": ro.qpos[:, self.index.arm_qpos].astype(xp.float32),
                "state": state}

    def observe(self, state: EnvState, render_images: bool = True) -> dict:
        obs = self.proprio(state.ro)
        if render_images and self._renderer is not None:
            obs.update(self.render(state))
        return obs

    def render(self, state: EnvState) -> dict:
        """{'agentview_image': uint8[N, H, W, 3], 'robot0_eye_in_hand_image': ...} for the configured cameras."""
        if self._renderer is None:
            raise ValueError("no cameras configured: make(..., cameras=('agentview', 'robot0_eye_in_hand'))")
        if isinstance(self._renderer, render.CPURenderer):
            if self.cfg.backend == "c":
                datas = self._host_datas(state)
            else:
                datas = load_mjx().get_data(self.model, jax.device_get(state.physics))
                if not isinstance(datas, list):
                    datas = [datas]
            overrides = None
            if self._perturber is not None and state.pert is not None:
                pert = jax.device_get(state.pert)
                overrides = [self._perturber.overrides(pert, i) for i in range(len(datas))]
            images = self._renderer.render(datas, overrides)
        elif isinstance(self._renderer, render.WarpStateRenderer):  # pragma: no cover - warp
            images = self._renderer.render_qpos(np.asarray(state.ro.qpos))
        else:  # pragma: no cover - warp
            images, _ = self._renderer.render(self.physics.m, state.physics)
        if (self._perturber is not None and self.cfg.perturb.noise and state.pert is not None
                and "agentview" in images):
            images = dict(images)
            images["agentview"] = self._perturber.noise(np.asarray(images["agentview"]),
                                                        jax.device_get(state.pert), np.asarray(state.t))
        return {f"{c}_image": v for c, v in images.items()}

    def _host_datas(self, state):
        p = self.physics
        p._load(state.physics)
        for d in p.datas:
            mujoco.mj_kinematics(self.model, d)
            mujoco.mj_camlight(self.model, d)
        return p.datas

    def success(self, state: EnvState):
        return self._goal(state.ro)


_WARMED = set()


def warm_warp_renderer(task_name: str = "libero_spatial/0", image_size=128) -> None:
    """One C state through the MJX-Warp renderer in this process: fills warp's kernel cache before worker
    processes start (each would otherwise build the same kernels at the same time, minutes on a fresh machine).
    Once per process and image size: the cache is on disk, and each extra renderer is GPU work for nothing."""
    if image_size in _WARMED:
        return
    _WARMED.add(image_size)
    env = make(task_name, num_envs=1, backend="c", renderer="warp", cameras=("agentview",), image_size=image_size)
    np.asarray(env.observe(env.reset(jax.random.split(jax.random.key(0), 1), init_ids=[0]))["agentview_image"])


@functools.lru_cache(maxsize=16)
def _compile_with_backgrounds(task, sim):
    """(MjModel, SceneIndex) of the task scene plus the background-perturbation textures (same physics)."""
    m = mujoco.MjModel.from_xml_string(augment_xml(assembly.build_xml(task, sim)))
    return m, assembly.index_scene(task, m)


def make(name: str, num_envs: int = 1, *, backend: str = "c", **kwargs) -> Env:
    """make('libero_spatial/<task name or index>', num_envs=N, backend='c'|'mjx', impl='jax'|'warp',
    cameras=('agentview', 'robot0_eye_in_hand'), image_size=128, init='fixed'|'random', sim=SimConfig(),
    perturb=Perturbation(...) | 'camera=2,light=1')."""
    fields = {f.name for f in dataclasses.fields(EnvConfig)}
    unknown = set(kwargs) - fields
    if unknown:
        raise ValueError(f"unknown make() options {sorted(unknown)}; known: {sorted(fields)}")
    if "cameras" in kwargs:
        kwargs["cameras"] = tuple(kwargs["cameras"])
    return Env(get_task(name), num_envs, EnvConfig(backend=backend, **kwargs))
