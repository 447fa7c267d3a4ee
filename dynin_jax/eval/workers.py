"""Env workers: each owns whole lanes and runs their jobs in order, returning futures.

`ThreadWorker`: one thread in this process (MJX on the device, fakes in tests; C MuJoCo holds the GIL
between its short C calls, so threads mostly buy overlap with device-side policy queries).
`ProcessWorker`: a spawned process (true parallel C MuJoCo + CPU rendering on many cores); JAX in the
worker is pinned to the CPU so it never touches the accelerator the policy uses.
"""

from __future__ import annotations

import collections
import concurrent.futures as cf
import os
import threading
import traceback

from dynin_jax.eval.lanes import RunSpec, WorkerCore
from dynin_jax.eval.worker_env import temporary_environ, worker_environ


class ThreadWorker:
    def __init__(self, spec: RunSpec, lane_ids):
        self._pool = cf.ThreadPoolExecutor(max_workers=1, thread_name_prefix="eval-env")
        self._core = self._pool.submit(WorkerCore, spec, list(lane_ids)).result()

    def submit(self, method: str, *args) -> cf.Future:
        return self._pool.submit(getattr(self._core, method), *args)

    def close(self):
        self._pool.shutdown(wait=True, cancel_futures=True)


class WorkerError(RuntimeError):
    pass


def _serve(conn, spec, lane_ids, environ):
    os.environ.update(environ)
    if spec.renderer != "warp":  # C MuJoCo only: stay off the accelerator (MJX-Warp frames need it)
        try:
            import jax
            jax.config.update("jax_platforms", "cpu")
        except Exception:  # noqa: BLE001 - a worker without jax still serves fakes
            pass
    try:
        core = WorkerCore(spec, lane_ids)
        conn.send(("ok", None))
    except BaseException:  # noqa: BLE001 - reported to the parent
        conn.send(("err", traceback.format_exc()))
        return
    while True:
        try:
            msg = conn.recv()
        except EOFError:
            return
        if msg is None:
            return
        method, args = msg
        try:
            conn.send(("ok", getattr(core, method)(*args)))
        except BaseException:  # noqa: BLE001
            conn.send(("err", traceback.format_exc()))


class ProcessWorker:
    def __init__(self, spec: RunSpec, lane_ids, index: int = 0):
        import multiprocessing as mp
        ctx = mp.get_context("spawn")
        self._conn, child = ctx.Pipe()
        environ = {**worker_environ(spec.renderer, index), "OMP_NUM_THREADS": "1"}
        self._proc = ctx.Process(target=_serve, args=(child, spec, list(lane_ids), environ), daemon=True)
        with temporary_environ(environ):    # the child's interpreter starts with these (before it imports jax)
            self._proc.start()
        child.close()
        status, payload = self._conn.recv()
        if status != "ok":
            raise WorkerError(f"env worker failed to start:\n{payload}")
        self._futures: collections.deque = collections.deque()
        self._lock = threading.Lock()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self):
        while True:
            try:
                status, payload = self._conn.recv()
            except (EOFError, OSError):
                with self._lock:
                    while self._futures:
                        self._futures.popleft().set_exception(WorkerError("env worker process exited"))
                return
            with self._lock:
                fut = self._futures.popleft()
            if status == "ok":
                fut.set_result(payload)
            else:
                fut.set_exception(WorkerError(f"env worker job failed:\n{payload}"))

    def submit(self, method: str, *args) -> cf.Future:
        fut: cf.Future = cf.Future()
        with self._lock:
            self._futures.append(fut)
            self._conn.send((method, args))
        return fut

    def close(self):
        try:
            self._conn.send(None)
        except (OSError, BrokenPipeError):
            pass
        self._proc.join(timeout=10)
        if self._proc.is_alive():
            self._proc.terminate()


def make_workers(kind: str, spec: RunSpec, lane_ids_per_worker) -> list:
    workers = []
    try:
        for i, ids in enumerate(lane_ids_per_worker):
            workers.append(ThreadWorker(spec, ids) if kind == "thread" else ProcessWorker(spec, ids, index=i))
    except BaseException:
        for w in workers:
            w.close()
        raise
    return workers
