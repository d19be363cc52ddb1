r"""A study: a list of tasks → results, run serially, on local processes or on Ray.

A :class:`Task` is one unit of work (e.g. one row of a table for one seed): a stable,
unique ``id``, a module-level function ``fn(settings, inputs) -> result``, JSON settings,
and the ids of the tasks whose results it needs (``deps``; they arrive as
``inputs[dep_id]``). :func:`run_tasks` runs every task once its dependencies are done:

- every finished task is appended at once to ``out/tasks.jsonl`` (one JSON line, flushed
  and ``fsync``-ed), so an interrupted study loses only the tasks in flight;
- ``resume=True`` reads that file, skips the tasks recorded as finished (their settings
  must equal the requested ones) and runs the rest, including the failed ones;
- a task that raises, or whose worker process dies, is recorded as failed with its error;
  the tasks that depend on it are recorded as failed without running; the others go on;
- results are the same whatever runs them: settings and results pass through JSON on every
  path (the serial one too), and a task's randomness must come from its settings (e.g. a
  seed in them, or :func:`task_seed` of its id), never from the worker.

Progress: one ``tqdm`` bar over all tasks; one log line (``logging``, logger
``l4acados.study``) per finished task, also written to ``out/study.log``.
"""

from __future__ import annotations

import dataclasses
import datetime
import hashlib
import json
import logging
import os
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from l4acados.errors import StudyError

__all__ = ["LOG_FILE", "RESULTS_FILE", "StudyRun", "Task", "TaskRecord", "load_records",
           "run_tasks", "task_seed"]

logger = logging.getLogger(__name__)

#: the JSON-lines file in the output folder
RESULTS_FILE = "tasks.jsonl"
#: the log file in the output folder (one line per finished task)
LOG_FILE = "study.log"


@dataclasses.dataclass(frozen=True)
class Task:
    """One unit of work: ``fn(settings, inputs)`` with ``inputs = {dep: result of dep}``.

    ``fn`` must be importable by its module and name (a module-level function), so that
    worker processes and Ray nodes can load it; ``settings`` must be JSON-serialisable and
    determine the result (seeds included); ``id`` must be unique within the study and stay
    the same between runs (``--resume`` matches tasks by it).
    """

    id: str
    fn: Callable[[dict[str, Any], dict[str, Any]], Any]
    settings: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    deps: tuple[str, ...] = ()


@dataclasses.dataclass
class TaskRecord:
    """What was recorded of one task (one line of ``tasks.jsonl``)."""

    id: str
    status: str  #: ``"ok"`` or ``"failed"``
    settings: dict[str, Any]
    deps: list[str]
    result: Any = None
    error: str | None = None
    traceback: str | None = None
    seconds: float | None = None  #: wall time of the task in its worker
    host: str | None = None
    pid: int | None = None
    finished: str | None = None  #: UTC time, ISO 8601
    resumed: bool = False  #: read from an earlier run (not written again)

    @property
    def ok(self) -> bool:
        """Whether the task finished without error."""
        return self.status == "ok"

    def line(self) -> str:
        """The record as one JSON line of ``tasks.jsonl``."""
        d = dataclasses.asdict(self)
        del d["resumed"]
        return json.dumps(d, allow_nan=True)


@dataclasses.dataclass
class StudyRun:
    """The records of all requested tasks, in the order of the task list."""

    records: dict[str, TaskRecord]
    out: Path | None
    backend: str

    @property
    def failed(self) -> list[TaskRecord]:
        """The records of the failed tasks."""
        return [r for r in self.records.values() if not r.ok]

    @property
    def resumed(self) -> int:
        """Number of tasks taken over from an earlier run (``resume=True``)."""
        return sum(r.resumed for r in self.records.values())

    def results(self) -> dict[str, Any]:
        """``{task id: result}`` of the finished tasks."""
        return {k: r.result for k, r in self.records.items() if r.ok}

    def summary(self) -> str:
        """E.g. ``"12 tasks: 11 finished (4 from an earlier run), 1 failed"``."""
        n, bad = len(self.records), len(self.failed)
        s = f"{n} tasks: {n - bad} finished"
        if self.resumed:
            s += f" ({self.resumed} from an earlier run)"
        return s + f", {bad} failed"


def task_seed(task_id: str, base: int = 0) -> int:
    """A 63-bit seed derived from ``task_id`` and ``base`` alone (``numpy.random.SeedSequence``
    of the id's SHA-256): the same on every machine and worker."""
    digest = hashlib.sha256(task_id.encode()).digest()
    words = [int.from_bytes(digest[i:i + 4], "little") for i in range(0, 32, 4)]
    state = np.random.SeedSequence([int(base), *words]).generate_state(2, dtype=np.uint32)
    return int((int(state[0]) << 31) ^ int(state[1]))


def _normalise(obj: Any, what: str) -> Any:
    try:
        return json.loads(json.dumps(obj, allow_nan=True))
    except (TypeError, ValueError) as exc:
        raise StudyError(f"{what}: expected JSON-serialisable values, got {exc}") from exc


def _check(tasks: list[Task]) -> None:
    ids = [t.id for t in tasks]
    seen: set[str] = set()
    dup = sorted({i for i in ids if i in seen or seen.add(i)})
    if dup:
        raise StudyError(f"task ids: expected unique ids, got duplicates {dup}")
    for t in tasks:
        if not isinstance(t.id, str) or not t.id:
            raise StudyError(f"task id: expected a non-empty string, got {t.id!r}")
        missing = [d for d in t.deps if d not in seen]
        if missing:
            raise StudyError(f"task {t.id!r}: depends on {missing}, which are not in the study")
        if not callable(t.fn):
            raise StudyError(f"task {t.id!r}: fn: expected a function, got {t.fn!r}")
    _topological(tasks)


def _topological(tasks: list[Task]) -> list[str]:
    """Task ids, every task after its dependencies (Kahn); a cycle is an error."""
    deps = {t.id: set(t.deps) for t in tasks}
    done: list[str] = []
    seen: set[str] = set()
    while len(done) < len(deps):
        ready = [i for i, d in deps.items() if i not in seen and d <= seen]
        if not ready:
            cycle = sorted(i for i in deps if i not in seen)
            raise StudyError(f"task dependencies: expected no cycles, got one among {cycle}")
        done += ready
        seen.update(ready)
    return done


def load_records(out: str | os.PathLike) -> dict[str, TaskRecord]:
    """The records of ``out/tasks.jsonl`` (the last one per id; a torn last line, from a
    run killed while writing, is skipped)."""
    path = Path(out) / RESULTS_FILE
    records: dict[str, TaskRecord] = {}
    if not path.exists():
        return records
    with path.open(encoding="utf-8") as f:
        for n, line in enumerate(f, 1):
            if not line.strip():
                continue
            try:
                d = json.loads(line)
                rec = TaskRecord(**d, resumed=True)
            except (ValueError, TypeError) as exc:
                logger.warning("%s:%d: unreadable record skipped (%s)", path, n, exc)
                continue
            records[rec.id] = rec
    return records


def _make_backend(workers: int, ray: str | None, start_method: str):
    from l4acados.study import backends

    if ray is not None:
        return backends.RayBackend(ray, num_cpus=workers if workers > 1 else None)
    if workers > 1:
        return backends.ProcessBackend(workers, start_method=start_method)
    return backends.SerialBackend()


def run_tasks(tasks: Iterable[Task], *, out: str | os.PathLike | None = None,
              workers: int = 1, ray: str | None = None, resume: bool = False,
              progress: bool = True, desc: str = "tasks",
              start_method: str = "spawn") -> StudyRun:
    """Run ``tasks`` (module docstring) and return their records.

    ``workers``: local worker processes (1: in this process); with ``ray`` the number of
    CPUs of the local Ray started for the run. ``ray``: ``None`` (no Ray), ``"local"``
    (a local Ray for this run), ``"auto"`` or an address of a running Ray cluster.
    ``out``: the folder of ``tasks.jsonl`` (``None``: nothing written, no ``resume``);
    without ``resume`` an existing file is renamed with a time stamp, never overwritten.
    """
    tasks = list(tasks)
    _check(tasks)
    if workers < 1:
        raise StudyError(f"workers: expected >= 1, got {workers}")
    settings = {t.id: _normalise(dict(t.settings), f"settings of task {t.id!r}")
                for t in tasks}
    by_id = {t.id: t for t in tasks}
    if resume and out is None:
        raise StudyError("resume: needs the output folder of the earlier run (out)")
    path = None if out is None else Path(out) / RESULTS_FILE
    records: dict[str, TaskRecord] = {}
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        if resume:
            for rid, rec in load_records(path.parent).items():
                if rid not in by_id:
                    continue
                if rec.settings != settings[rid]:
                    raise StudyError(
                        f"--resume: task {rid!r} was recorded in {path} with other settings "
                        f"({rec.settings}) than requested now ({settings[rid]}): use another "
                        "output folder, or the earlier options")
                if rec.ok:
                    records[rid] = rec
        elif path.exists() and path.stat().st_size > 0:
            stamp = datetime.datetime.now(datetime.UTC).strftime("%Y%m%dT%H%M%S")
            old = path.with_name(f"tasks.{stamp}.jsonl")
            path.rename(old)
            logger.info("moved the records of an earlier run to %s", old)
    from tqdm.auto import tqdm

    log = logging.getLogger("l4acados.study")
    level, handler = log.level, None
    if path is not None:  # one line per task in out/study.log, whatever the console shows
        handler = logging.FileHandler(path.with_name(LOG_FILE), encoding="utf-8")
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
        log.addHandler(handler)
        if log.getEffectiveLevel() > logging.INFO:
            log.setLevel(logging.INFO)
    n = len(tasks)
    waiting = [t for t in tasks if t.id not in records]
    bar = backend = sink = None

    def record(task_id: str, outcome: dict[str, Any]) -> None:
        rec = TaskRecord(id=task_id, settings=settings[task_id], deps=list(by_id[task_id].deps),
                         status=outcome["status"], error=outcome.get("error"),
                         traceback=outcome.get("traceback"), seconds=outcome.get("seconds"),
                         host=outcome.get("host"), pid=outcome.get("pid"),
                         finished=datetime.datetime.now(datetime.UTC).isoformat())
        if rec.ok:
            try:
                rec.result = _normalise(outcome.get("result"), f"result of task {task_id!r}")
            except StudyError as exc:
                rec.status, rec.error = "failed", str(exc)
        if sink is not None:
            sink.write(rec.line() + "\n")
            sink.flush()
            os.fsync(sink.fileno())
        records[task_id] = rec
        bar.update(1)
        n_bad = sum(not r.ok for r in records.values())
        bar.set_postfix_str(f"{n_bad} failed" if n_bad else "")
        where = f" on {rec.host}:{rec.pid}" if rec.host else ""
        if rec.ok:
            logger.info("[%d/%d] %s finished in %.2f s%s", len(records), n, task_id,
                        rec.seconds or 0.0, where)
        else:
            logger.warning("[%d/%d] %s failed%s: %s", len(records), n, task_id, where,
                           rec.error)

    # tasks that others wait for go first (critical path): count the transitive dependents
    children: dict[str, list[str]] = {t.id: [] for t in tasks}
    for t in tasks:
        for d in t.deps:
            children[d].append(t.id)
    below: dict[str, set[str]] = {}
    for t in reversed(_topological(tasks)):
        below[t] = set(children[t]).union(*(below[c] for c in children[t]))
    order = {t.id: i for i, t in enumerate(tasks)}
    ready: list[Task] = []

    def submit_ready() -> None:
        changed = True
        while changed:
            changed = False
            for t in list(waiting):
                if not all(d in records for d in t.deps):
                    continue
                waiting.remove(t)
                changed = True
                bad = [d for d in t.deps if not records[d].ok]
                if bad:
                    from l4acados.study.backends import failed

                    record(t.id, failed(f"not run: the tasks it depends on failed ({bad})"))
                else:
                    ready.append(t)
        ready.sort(key=lambda t: (-len(below[t.id]), order[t.id]))
        while ready and backend.pending() < backend.slots:
            t = ready.pop(0)
            inputs = {d: records[d].result for d in t.deps}
            backend.submit(t.id, (t.fn, settings[t.id], inputs))

    try:
        bar = tqdm(total=n, initial=len(records), desc=desc, unit="task",
                   disable=not progress)
        if waiting:
            backend = _make_backend(workers, ray, start_method)
            sink = path.open("a", encoding="utf-8") if path is not None else None
            submit_ready()
            while backend.pending():
                for task_id, outcome in backend.wait():
                    record(task_id, outcome)
                submit_ready()
        run = StudyRun(records={t.id: records[t.id] for t in tasks},
                       out=None if out is None else Path(out),
                       backend="none" if backend is None else backend.name)
        logger.info("%s (%s)", run.summary(), run.backend)
    finally:
        if bar is not None:
            bar.close()
        if backend is not None:
            backend.close()
        if sink is not None:
            sink.close()
        if handler is not None:
            log.removeHandler(handler)
            handler.close()
            log.setLevel(level)
    return run
