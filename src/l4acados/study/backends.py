"""Where the tasks of a study run: this process, local worker processes, or Ray.

Each backend takes tasks (``submit``) and hands back finished ones (``wait``) as
``(task_id, outcome)`` with ``outcome`` the dict of :func:`execute`. A task's own exception
is caught in the worker; a worker that dies (killed, segfault, out of memory) is turned into
a failed outcome by the backend, and the other tasks go on.

Local processes (:class:`ProcessBackend`): a ``concurrent.futures.ProcessPoolExecutor``
with the ``spawn`` (or ``forkserver``) start method, never ``fork`` (acados, torch and BLAS
thread pools do not survive a fork). When a worker dies the pool breaks and every task in
flight is lost without telling which one killed it: those tasks are run again, one at a
time, in a fresh pool, and a task that kills its worker while running alone is recorded
as failed.
"""

from __future__ import annotations

import collections
import concurrent.futures as cf
import logging
import multiprocessing
import os
import re
import socket
import sys
import time
import traceback
from collections.abc import Callable
from typing import Any

from l4acados.errors import OptionalDependencyError

__all__ = ["ProcessBackend", "RayBackend", "SerialBackend", "execute"]

logger = logging.getLogger(__name__)

_ANSI = re.compile(r"\x1b\[[0-9;]*m")
Outcome = dict[str, Any]
Payload = tuple[Callable[..., Any], dict[str, Any], dict[str, Any]]


def execute(fn: Callable[..., Any], settings: dict[str, Any],
            inputs: dict[str, Any]) -> Outcome:
    """Run ``fn(settings, inputs)``; the outcome says ``ok`` or ``failed`` with the error."""
    t0 = time.perf_counter()
    where = {"host": socket.gethostname(), "pid": os.getpid()}
    try:
        result = fn(settings, inputs)
    except Exception as exc:  # recorded, the study goes on
        return {"status": "failed", "error": f"{type(exc).__name__}: {exc}",
                "traceback": traceback.format_exc(), "seconds": time.perf_counter() - t0,
                **where}
    return {"status": "ok", "result": result, "seconds": time.perf_counter() - t0, **where}


def failed(error: str) -> Outcome:
    return {"status": "failed", "error": error, "traceback": None, "seconds": None,
            "host": None, "pid": None}


class SerialBackend:
    """Runs each task in this process when :meth:`wait` is called (in submission order)."""

    name = "serial"
    slots = 1

    def __init__(self) -> None:
        self._queue: collections.deque[tuple[str, Payload]] = collections.deque()

    def submit(self, task_id: str, payload: Payload) -> None:
        self._queue.append((task_id, payload))

    def pending(self) -> int:
        return len(self._queue)

    def wait(self) -> list[tuple[str, Outcome]]:
        task_id, payload = self._queue.popleft()
        return [(task_id, execute(*payload))]

    def close(self) -> None:
        self._queue.clear()


class ProcessBackend:
    """``workers`` local processes (module docstring)."""

    name = "processes"

    def __init__(self, workers: int, *, start_method: str = "spawn") -> None:
        if workers < 1:
            raise ValueError(f"workers: expected >= 1, got {workers}")
        if start_method not in ("spawn", "forkserver"):
            raise ValueError(f"start_method: expected 'spawn' or 'forkserver', got "
                             f"{start_method!r} (fork is unsafe with acados and torch)")
        self.workers = self.slots = int(workers)
        self._ctx = multiprocessing.get_context(start_method)
        self._pool = self._new_pool()
        self._queue: collections.deque[tuple[str, Payload]] = collections.deque()
        self._running: dict[cf.Future, tuple[str, Payload]] = {}
        self._suspects: set[str] = set()

    def _new_pool(self) -> cf.ProcessPoolExecutor:
        return cf.ProcessPoolExecutor(max_workers=self.workers, mp_context=self._ctx)

    def submit(self, task_id: str, payload: Payload) -> None:
        self._queue.append((task_id, payload))
        self._fill()

    def pending(self) -> int:
        return len(self._queue) + len(self._running)

    def _fill(self) -> None:
        while self._queue and len(self._running) < self.workers:
            task_id, payload = self._queue[0]
            running_suspect = any(t in self._suspects for t, _ in self._running.values())
            if running_suspect or (task_id in self._suspects and self._running):
                return  # a suspect runs alone
            try:
                fut = self._pool.submit(execute, *payload)
            except cf.process.BrokenProcessPool:
                # a worker died since the last wait: the running tasks' futures fail as well
                # and wait() recovers them; with none running, a new pool takes this task
                if self._running:
                    return
                self._pool.shutdown(wait=False, cancel_futures=True)
                self._pool = self._new_pool()
                continue
            self._queue.popleft()
            self._running[fut] = (task_id, payload)

    def wait(self) -> list[tuple[str, Outcome]]:
        done, _ = cf.wait(list(self._running), return_when=cf.FIRST_COMPLETED)
        out: list[tuple[str, Outcome]] = []
        lost: list[tuple[str, Payload]] = []
        for fut in done:
            task_id, payload = self._running.pop(fut)
            try:
                out.append((task_id, fut.result()))
            except cf.process.BrokenProcessPool:
                lost.append((task_id, payload))
            except Exception as exc:  # e.g. the arguments or the result did not pickle
                out.append((task_id, failed(f"{type(exc).__name__}: {exc}")))
        if lost:
            for fut, (task_id, payload) in list(self._running.items()):
                if fut.done() and fut.exception() is None:
                    out.append((task_id, fut.result()))
                else:
                    lost.append((task_id, payload))
            self._running.clear()
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = self._new_pool()
            if len(lost) == 1:
                task_id = lost[0][0]
                self._suspects.discard(task_id)
                out.append((task_id, failed(
                    "the worker process running this task died (killed or crashed)")))
            else:
                logger.warning("a worker process died while %d tasks ran (%s): running them "
                               "again one at a time", len(lost), ", ".join(t for t, _ in lost))
                for task_id, payload in reversed(lost):
                    self._suspects.add(task_id)
                    self._queue.appendleft((task_id, payload))
        for task_id, _ in out:
            self._suspects.discard(task_id)
        self._fill()
        return out

    def close(self) -> None:
        self._queue.clear()
        self._pool.shutdown(wait=True, cancel_futures=True)


def import_ray():
    try:
        import ray
    except ImportError as exc:
        raise OptionalDependencyError(
            f"--ray needs Ray, which is not installed ({exc}): `pip install 'l4acados[ray]'` "
            "(or `pip install ray`), on every node of the cluster") from exc
    return ray


class RayBackend:
    """Tasks as Ray remote functions (one CPU each).

    ``address``: ``None`` or ``"local"`` starts a local Ray for the run with ``num_cpus``
    (default: all CPUs) and no dashboard, shut down in :meth:`close`; ``"auto"`` or
    ``"HOST:PORT"`` / ``"ray://HOST:PORT"`` connect to a running cluster. Tasks are not
    retried by Ray (``max_retries=0``): a task whose worker dies is recorded as failed,
    and ``--resume`` runs it again.
    """

    name = "ray"

    def __init__(self, address: str | None = None, *, num_cpus: int | None = None) -> None:
        ray = import_ray()
        self._ray = ray
        local = address in (None, "", "local")
        if ray.is_initialized():
            self._owned = False
        elif local:
            # workers see this process's import path, as local worker processes do
            path = os.pathsep.join(p for p in sys.path if p and os.path.isdir(p))
            ray.init(address="local", num_cpus=num_cpus or os.cpu_count(),
                     include_dashboard=False,
                     log_to_driver=False, runtime_env={"env_vars": {"PYTHONPATH": path}})
            self._owned = True
        else:
            ray.init(address=address, log_to_driver=False)
            self._owned = True
        self._remote = ray.remote(num_cpus=1, max_retries=0)(execute)
        self._running: dict[Any, str] = {}
        resources = ray.cluster_resources()
        #: tasks handed to Ray at a time (the cluster's CPUs): the runner keeps the rest,
        #: so that tasks others depend on can go first
        self.slots = max(1, int(resources.get("CPU", 1)))
        logger.info("Ray %s: %s CPUs in the cluster", "local" if local else address,
                    resources.get("CPU"))

    def submit(self, task_id: str, payload: Payload) -> None:
        self._running[self._remote.remote(*payload)] = task_id

    def pending(self) -> int:
        return len(self._running)

    def wait(self) -> list[tuple[str, Outcome]]:
        done, _ = self._ray.wait(list(self._running), num_returns=1)
        out = []
        for ref in done:
            task_id = self._running.pop(ref)
            try:
                out.append((task_id, self._ray.get(ref)))
            except self._ray.exceptions.RayError as exc:  # a dead worker or node
                text = _ANSI.sub("", str(exc)).strip()
                last = text.splitlines()[-1] if text else ""
                out.append((task_id, {**failed(f"{type(exc).__name__}: {last}"),
                                      "traceback": text}))
        return out

    def close(self) -> None:
        for ref in list(self._running):
            try:
                self._ray.cancel(ref, force=True)
            except Exception:  # pragma: no cover - best effort on shutdown
                logger.debug("could not cancel a Ray task", exc_info=True)
        self._running.clear()
        if self._owned:
            self._ray.shutdown()
