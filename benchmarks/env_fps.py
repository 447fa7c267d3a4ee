"""mjx_libero env throughput: control steps/s (20 Hz actions, substeps included), compile time, profile split.

One JSON object per line. CPU defaults (C MuJoCo backend, small batches):
    python benchmarks/env_fps.py
GPU (the lead runs this; MJX-JAX and MJX-Warp side by side, physics only and with both cameras at 128x128):
    XLA_FLAGS=--xla_gpu_triton_gemm_any=true python benchmarks/env_fps.py --backend mjx --impl jax,warp \
        --num-envs 1,64,512,2048,4096 --cameras 0,2 --steps 50 --profile
`--cameras 2` renders agentview + wrist every step: on MJX it needs impl=warp (the MJX-Warp batch renderer);
on the C backend it uses mujoco.Renderer per world (EGL/OSMesa). impl=warp is skipped when `import warp` fails.
"""

from __future__ import annotations

import argparse
import cProfile
import json
import os
import platform
import pstats
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from dynin_jax.envs import mjx_libero  # noqa: E402
from dynin_jax.envs.mjx_libero import scene  # noqa: E402

CAMS = ("agentview", "robot0_eye_in_hand")


def _device() -> str:
    d = jax.devices()[0]
    return f"{d.platform}:{getattr(d, 'device_kind', '')}" if d.platform != "cpu" else f"cpu:{platform.processor() or 'x86'}"


def _actions(n, k):
    rng = np.random.default_rng(k)
    a = rng.uniform(-0.3, 0.3, (n, 7)).astype(np.float32)
    a[:, 6] = -1.0
    return a


def bench_c(task, n, cams, steps, size, profile, sim):
    env = mjx_libero.make(task, num_envs=n, backend="c", cameras=CAMS if cams else (), image_size=size, sim=sim)
    t0 = time.perf_counter()
    state = env.reset(jax.random.split(jax.random.key(0), n), init_ids=np.arange(n) % 50)
    reset_s = time.perf_counter() - t0
    acts = [_actions(n, k) for k in range(steps)]
    state, *_ = env.step(state, acts[0])
    t0 = time.perf_counter()
    for a in acts:
        state, *_ = env.step(state, a)
    dt = time.perf_counter() - t0
    out = {"env_steps_per_s": n * steps / dt, "frames_per_s": n * steps * len(CAMS) / dt if cams else 0.0,
           "ms_per_step": round(1e3 * dt / steps, 3), "reset_s": round(reset_s, 3), "compile_s": 0.0}
    prof = None
    if profile:  # a second, profiled pass: cProfile inflates Python time, so report shares of its total
        prof = cProfile.Profile()
        t0 = time.perf_counter()
        prof.enable()
        for a in acts:
            state, *_ = env.step(state, a)
        prof.disable()
        dt = time.perf_counter() - t0
    if prof:
        st = pstats.Stats(prof)
        split = {"mj_step1 (kinematics+collision+velocity)": 0.0, "mj_step2 (actuation+solver+integrate)": 0.0,
                 "controller (jacobians, mass matrix, OSC)": 0.0, "render": 0.0}
        for (file, _, fn), (_, _, tt, ct, _) in st.stats.items():
            if "mj_step1" in fn:
                split["mj_step1 (kinematics+collision+velocity)"] += tt
            elif "mj_step2" in fn:
                split["mj_step2 (actuation+solver+integrate)"] += tt
            elif fn in ("_gather", "osc_torques") and "mjx_libero" in file:
                split["controller (jacobians, mass matrix, OSC)"] += ct
            elif fn == "render" and "render.py" in file:
                split["render"] += ct
        split["other (python: goals, predicates, observations)"] = dt - sum(split.values())
        out["profile_share"] = {k: round(v / dt, 3) for k, v in split.items()}
    return out


def bench_mjx(task, n, cams, steps, size, impl, profile, sim):
    env = mjx_libero.make(task, num_envs=n, backend="mjx", impl=impl, sim=sim,
                          cameras=CAMS if cams else (), image_size=size,
                          renderer="warp" if cams else "auto")
    keys = jax.random.split(jax.random.key(0), n)
    t0 = time.perf_counter()
    state = env.reset(keys, init_ids=np.arange(n) % 50)
    jax.block_until_ready(state.ro.qpos)
    reset_s = time.perf_counter() - t0
    if cams:
        rend = env._renderer

        def step(s, a):
            s, r, _ = env._step_mjx(s, a)
            images, _ = rend.render(env.physics.m, s.physics)
            return s, images
        step = jax.jit(step)
    else:
        step = env._mjx_step
    acts = [jnp.asarray(_actions(n, k)) for k in range(steps)]
    t0 = time.perf_counter()
    out_state = step(state, acts[0])
    jax.block_until_ready(out_state)
    compile_s = time.perf_counter() - t0
    state = out_state[0]
    t0 = time.perf_counter()
    for a in acts:
        state = step(state, a)[0]
    jax.block_until_ready(state.ro.qpos)
    dt = time.perf_counter() - t0
    out = {"env_steps_per_s": n * steps / dt, "frames_per_s": n * steps * len(CAMS) / dt if cams else 0.0,
           "reset_s": round(reset_s, 3), "compile_s": round(compile_s, 2)}
    if profile:
        out["profile_ms_per_step"] = (profile_mjx(env, state, acts[0]) if impl == "jax"
                                      else profile_warp(env, state, acts[0], cams))
    return out


def _timeit(fn, *args, reps=5):
    r = fn(*args)
    jax.block_until_ready(r)
    t0 = time.perf_counter()
    for _ in range(reps):
        r = fn(*args)
    jax.block_until_ready(r)
    return (time.perf_counter() - t0) / reps


def profile_mjx(env, state, action):
    """ms per control step of each stage, timed as separately jitted vmapped functions (x substeps)."""
    from mujoco import mjx
    m, sub = env.physics.m, env.cfg.sim.substeps
    d = state.physics
    vm = lambda f: jax.jit(jax.vmap(f))  # noqa: E731
    coll = vm(lambda d: mjx.collision(m, d))
    pos = vm(lambda d: mjx.fwd_position(m, d))
    vel = vm(lambda d: mjx.fwd_velocity(m, d))
    solve = vm(lambda d: mjx.solve(m, mjx.fwd_acceleration(m, mjx.fwd_actuation(m, d))))
    integ = vm(lambda d: mjx.implicit(m, d))
    ctrl = vm(lambda d: env.physics._inputs(d))
    from dynin_jax.envs.mjx_libero.physics import controller
    inputs = ctrl(d)
    goal = (inputs[6], inputs[7])
    osc = jax.jit(jax.vmap(lambda *x: controller.osc_torques(*x)))
    res = {
        "collision": _timeit(coll, d),
        "fwd_position (kinematics, inertia, collision, constraint rows)": _timeit(pos, d),
        "fwd_velocity": _timeit(vel, d),
        "actuation + acceleration + solver": _timeit(solve, d),
        "integrate (implicitfast)": _timeit(integ, d),
        "controller inputs (jac, full_m)": _timeit(ctrl, d),
        "osc math": _timeit(osc, *inputs, goal[0], goal[1], state.q_null),
    }
    res = {k: round(1e3 * v * sub, 3) for k, v in res.items()}
    res["full control step"] = round(1e3 * _timeit(env._mjx_step, state, action), 3)
    return res


def profile_warp(env, state, action, cams):
    """MJX-Warp: ms per control step of each stage (x substeps where the stage runs per substep). Warp's
    `mjx.step` is one fused call (collision, constraints, solver, integration), so it is timed as a whole."""
    from mujoco import mjx
    from dynin_jax.envs.mjx_libero.physics import controller
    m, sub, d = env.physics.m, env.cfg.sim.substeps, state.physics
    vm = lambda f: jax.jit(jax.vmap(f))  # noqa: E731
    fwd = vm(lambda d: mjx.forward(m, d))
    stp = vm(lambda d: mjx.step(m, d))
    ctrl = vm(lambda d: env.physics._inputs(d))
    inputs = ctrl(d)
    osc = jax.jit(jax.vmap(lambda *x: controller.osc_torques(*x)))
    res = {
        "step (collision + constraints + solver + integration + position/velocity)": _timeit(stp, d),
        "forward (kinematics, collision, constraint rows, no integration)": _timeit(fwd, d),
        "controller inputs (jac, full_m)": _timeit(ctrl, d),
        "osc math": _timeit(osc, *inputs, inputs[6], inputs[7], state.q_null),
    }
    res = {k: round(1e3 * v * sub, 3) for k, v in res.items()}
    if cams:
        rend = env._renderer
        res["render both cameras (BVH refit + ray trace)"] = round(
            1e3 * _timeit(jax.jit(lambda d: rend.render(m, d)[0]), d), 3)
    res["full control step (physics only)"] = round(1e3 * _timeit(env._mjx_step, state, action), 3)
    return res


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="libero_spatial/0")
    ap.add_argument("--backend", default="c", choices=("c", "mjx"))
    ap.add_argument("--impl", default="jax", help="comma list for --backend mjx: jax,warp")
    ap.add_argument("--num-envs", default="1,4,16")
    ap.add_argument("--cameras", default="0,2", help="comma list of 0 (physics only) / 2 (both cameras)")
    ap.add_argument("--image-size", type=int, default=128)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--profile", action="store_true")
    ap.add_argument("--libero-timing", action="store_true", help="0.002 s x 25 substeps instead of 0.005 x 10")
    args = ap.parse_args(argv)
    sim = scene.SimConfig.libero() if args.libero_timing else scene.SimConfig()
    impls = args.impl.split(",") if args.backend == "mjx" else ["c"]
    for impl in impls:
        if impl == "warp":
            from dynin_jax.envs.mjx_libero.physics.mjx_backend import warp_available
            if not warp_available():
                print(json.dumps({"impl": "warp", "skipped": "import warp failed"}), flush=True)
                continue
        for cams in (int(c) for c in args.cameras.split(",")):
            if cams and args.backend == "mjx" and impl != "warp":
                print(json.dumps({"impl": impl, "cameras": cams, "skipped": "batch rendering needs impl=warp"}),
                      flush=True)
                continue
            for n in (int(x) for x in args.num_envs.split(",")):
                rec = {"task": args.task, "backend": args.backend, "impl": impl, "num_envs": n, "cameras": cams,
                       "image_size": args.image_size if cams else 0, "timestep": sim.timestep,
                       "substeps": sim.substeps, "device": _device()}
                try:
                    if args.backend == "c":
                        rec.update(bench_c(args.task, n, cams, args.steps, args.image_size, args.profile, sim))
                    else:
                        rec.update(bench_mjx(args.task, n, cams, args.steps, args.image_size, impl, args.profile,
                                             sim))
                except Exception as e:  # noqa: BLE001 - report and go on to the next size
                    rec["error"] = f"{type(e).__name__}: {e}"[:500]
                print(json.dumps(rec), flush=True)


if __name__ == "__main__":
    main()
