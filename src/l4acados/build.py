"""Code generation and compilation of acados solvers into a hashed, locked cache.

The only module of l4acados that writes solvers to disk. A solver lives in
``<cache>/solvers/<name>_<key>/`` where ``key`` hashes the full generated problem
description (acados' own JSON view of the OCP, with the CasADi expressions serialized),
the acados installation in use (its fingerprint: which acados, its libraries, its
``acados_template`` and renderer), casadi, the interpreter and the interface. Hence

- constructing the same problem again, in this or a new process, reuses the build;
- two different problems with the same model name never collide (the C symbols carry
  the key too: the model is renamed ``<name>_<key[:10]>`` before generation);
- two processes building the same key at once serialize on a file lock, and a build
  counts as present only once its marker file was written last;
- an entry that fails to load (a corrupted or truncated library, a missing file, a marker
  of another acados or interpreter) is removed and rebuilt once, with a warning naming it;
  only a second failure raises :class:`~l4acados.errors.BuildError`.
"""

from __future__ import annotations

import contextlib
import copy
import hashlib
import importlib.util
import json
import logging
import os
import shutil
import subprocess
import sys
import time
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from l4acados import _compat
from l4acados._acados import acados, build_env, cache_root, make_executable, quiet
from l4acados._exchange import MODEL_NAME_PLACEHOLDER, MODEL_NAME_UPPER_PLACEHOLDER
from l4acados.errors import BuildError, L4acadosWarning

__all__ = ["BuildInfo", "build_ocp_solver", "build_sim_solver", "clear_cache", "problem_key"]

logger = logging.getLogger(__name__)
#: what a user should see happen (the command line shows its INFO records)
progress = logging.getLogger("l4acados.progress")

_MARKER = "l4acados_build.json"
_FORMAT = "2"  # bump when the build procedure changes


@dataclass(frozen=True)
class BuildInfo:
    """Where a solver was built, with which acados, and whether it came from the cache."""

    directory: Path
    key: str
    model_name: str
    cached: bool
    seconds: float
    #: the acados it was built with (``AcadosInstallation.as_dict()``: kind, version, root,
    #: OpenMP, renderer, fingerprint, ...)
    acados: Mapping[str, Any] = field(default_factory=dict)


def problem_key(obj: Any, *, kind: Literal["ocp", "sim"], interface: str,
                extra: Mapping[str, str] | None = None) -> str:
    """SHA-256 over the problem description, the acados installation (its fingerprint),
    casadi, the interpreter and ``extra`` sources."""
    desc = _compat.problem_description(obj, kind)
    h = hashlib.sha256()
    h.update(json.dumps(desc, default=_compat.json_default, sort_keys=True).encode())
    inst = acados()
    h.update(f"|{kind}|{interface}|{inst.kind}|{inst.fingerprint}|{inst.casadi_version}|"
             f"{sys.implementation.cache_tag}|{_FORMAT}".encode())
    for name in sorted(extra or {}):
        h.update(f"|{name}|".encode() + extra[name].encode())
    return h.hexdigest()


@contextlib.contextmanager
def _restore_cwd():
    cwd = os.getcwd()
    try:
        yield
    finally:
        os.chdir(cwd)


def _run_make(directory: Path, target: str) -> None:
    proc = subprocess.run([make_executable(), target], cwd=directory, env=build_env(),
                          capture_output=True, text=True)
    if proc.returncode != 0:
        out = (proc.stdout + "\n" + proc.stderr).strip().splitlines()
        tail = "\n".join(out[-40:])
        raise BuildError(f"`make {target}` failed in {directory} (exit {proc.returncode}):\n{tail}")


def _load_extension(path: Path, module_name: str):
    if not path.is_file():
        raise ImportError(f"the compiled interface {path} is missing")
    spec = importlib.util.spec_from_file_location(module_name, path)
    if spec is None or spec.loader is None:
        raise ImportError(f"cannot load the compiled interface {path}")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@dataclass
class _Entry:
    """One cache entry being built or loaded."""

    obj: Any
    kind: Literal["ocp", "sim"]
    use_cython: bool
    key: str
    name: str
    directory: Path
    extra_files: dict[str, str]

    @property
    def marker(self) -> Path:
        return self.directory / _MARKER

    @property
    def json_file(self) -> Path:
        return self.directory / f"acados_{self.kind}.json"

    def info(self, cached: bool, seconds: float) -> BuildInfo:
        return BuildInfo(self.directory, self.key, self.name, cached, seconds,
                         acados().as_dict())


def _marker_ok(entry: _Entry, *, warn: bool = False) -> bool:
    """A finished build of this key with this acados (the marker is written last). A
    marker of another acados or interpreter counts as no build (with ``warn``, says so)."""
    try:
        meta = json.loads(entry.marker.read_text())
    except FileNotFoundError:
        return False
    except (OSError, ValueError) as exc:
        if warn:
            warnings.warn(f"cache entry {entry.directory.name} has an unreadable marker "
                          f"({exc}); removing and rebuilding it", L4acadosWarning, stacklevel=4)
        return False
    libs = meta.get("libraries", {})
    for fname, size in libs.items():  # a truncated library would crash dlopen (SIGBUS)
        path = entry.directory / fname
        actual = path.stat().st_size if path.is_file() else None
        if actual != size:
            if warn:
                warnings.warn(f"cache entry {entry.directory.name}: {fname} is "
                              f"{'missing' if actual is None else f'{actual} bytes'}, was "
                              f"built with {size}; removing and rebuilding it",
                              L4acadosWarning, stacklevel=4)
            return False
    mine = (entry.key, acados().fingerprint, sys.implementation.cache_tag)
    theirs = (meta.get("key"), meta.get("acados_fingerprint"), meta.get("python"))
    if theirs != mine:
        if warn:
            warnings.warn(f"cache entry {entry.directory.name} was built with another acados "
                          f"or interpreter ({meta.get('acados_fingerprint')}, "
                          f"{meta.get('python')}; this is {mine[1]}, {mine[2]}); removing and "
                          "rebuilding it", L4acadosWarning, stacklevel=4)
        return False
    return True


def _build_into(entry: _Entry) -> float:
    """Generate and compile ``entry`` into its (emptied) directory; call under its lock."""
    t0 = time.perf_counter()
    directory, obj = entry.directory, entry.obj
    if directory.exists():
        shutil.rmtree(directory)
    directory.mkdir(parents=True)
    for fname, text in entry.extra_files.items():
        (directory / fname).write_text(text.replace(MODEL_NAME_PLACEHOLDER, entry.name)
                                       .replace(MODEL_NAME_UPPER_PLACEHOLDER, entry.name.upper()))
    if entry.kind == "ocp":
        _compat.set_acados_paths(obj)
    try:
        with _restore_cwd(), quiet():
            _compat.generate(obj, entry.kind, entry.json_file)
    except Exception as exc:
        raise BuildError(f"acados code generation failed for model {entry.name!r}: "
                         f"{type(exc).__name__}: {exc}") from exc
    target = f"{entry.kind}_cython" if entry.use_cython else f"{entry.kind}_shared_lib"
    _run_make(directory, target)
    elapsed = time.perf_counter() - t0
    inst = acados()
    meta = {"key": entry.key, "kind": entry.kind, "use_cython": entry.use_cython,
            "model": entry.name, "acados": inst.as_dict(),
            "acados_fingerprint": inst.fingerprint, "python": sys.implementation.cache_tag,
            "seconds": elapsed,
            "libraries": {p.name: p.stat().st_size for p in sorted(directory.glob("*.so"))}}
    tmp = directory / (_MARKER + ".tmp")
    tmp.write_text(json.dumps(meta, indent=2))
    tmp.replace(entry.marker)
    logger.info("built %s solver %s in %.1f s", entry.kind, entry.name, elapsed)
    return elapsed


def _cached_build(obj: Any, *, kind: Literal["ocp", "sim"], use_cython: bool,
                  cache_dir: str | os.PathLike | None,
                  extra_files: Mapping[str, str]) -> tuple[_Entry, BuildInfo]:
    interface = "cython" if use_cython else "ctypes"
    files = dict(extra_files)
    key = problem_key(obj, kind=kind, interface=interface, extra=files)
    name = f"{obj.model.name}_{key[:10]}"
    solvers = cache_root(cache_dir) / "solvers"
    entry = _Entry(obj, kind, use_cython, key, name, solvers / f"{name}_{kind}_{interface}",
                   files)
    t0 = time.perf_counter()
    _compat.set_problem_name(obj, name)
    _compat.set_export_paths(obj, entry.directory, entry.json_file)
    if _marker_ok(entry):
        return entry, entry.info(True, time.perf_counter() - t0)
    import filelock

    solvers.mkdir(parents=True, exist_ok=True)
    with filelock.FileLock(str(entry.directory) + ".lock"):
        # built by another process while we waited?
        if _marker_ok(entry, warn=entry.marker.exists()):
            return entry, entry.info(True, time.perf_counter() - t0)
        what = "OCP solver" if kind == "ocp" else "integrator"
        progress.info("building the %s %s, ~10-40 s, cached for the next run (in %s)",
                      what, name.rsplit("_", 1)[0], solvers)
        _build_into(entry)
    return entry, entry.info(False, time.perf_counter() - t0)


def _build_and_load(obj: Any, *, kind: Literal["ocp", "sim"], use_cython: bool,
                    cache_dir: str | os.PathLike | None, extra_files: Mapping[str, str],
                    load) -> tuple[Any, BuildInfo]:
    """Build (or reuse) and load; a cache entry that fails to load is rebuilt once."""
    entry, info = _cached_build(obj, kind=kind, use_cython=use_cython, cache_dir=cache_dir,
                                extra_files=extra_files)
    try:
        return load(entry), info
    except Exception as exc:  # a corrupted, truncated or foreign entry
        if not info.cached:
            raise BuildError(f"the freshly built solver in {entry.directory} does not load: "
                             f"{type(exc).__name__}: {exc}") from exc
        first = exc
    warnings.warn(f"cached solver {entry.directory.name} failed to load "
                  f"({type(first).__name__}: {first}); removing and rebuilding it",
                  L4acadosWarning, stacklevel=3)
    import filelock

    t0 = time.perf_counter()
    with filelock.FileLock(str(entry.directory) + ".lock"):
        _build_into(entry)
    info = entry.info(False, time.perf_counter() - t0)
    try:
        return load(entry), info
    except Exception as exc:
        raise BuildError(f"cache entry {entry.directory} was rebuilt after failing to load "
                         f"({type(first).__name__}: {first}) and still does not load: "
                         f"{type(exc).__name__}: {exc}") from exc


def _load(entry: _Entry) -> Any:
    """The solver object of a built entry (Cython extension or ctypes library)."""
    with quiet():
        if entry.use_cython:
            mod = _load_extension(entry.directory / f"acados_{entry.kind}_solver_pyx.so",
                                  f"acados_{entry.kind}_solver_pyx")
            return _compat.load_cython_solver(mod, entry.obj, entry.kind, entry.name)
        return _compat.load_ctypes_solver(entry.obj, entry.kind, entry.json_file)


def build_ocp_solver(ocp: Any, *, use_cython: bool | None = True,
                     cache_dir: str | os.PathLike | None = None,
                     extra_files: Mapping[str, str] | None = None) -> tuple[Any, BuildInfo]:
    """Generate, compile (or reuse) and load an acados OCP solver for ``ocp``.

    ``ocp`` is deep-copied; the caller's object is not modified. ``extra_files`` maps file
    names to sources written into the code export directory before generation (e.g. a
    custom update function); they enter the cache key as given, and the placeholder
    ``@L4A_MODEL_NAME@`` in them is replaced by the final (hash-suffixed) problem name.
    The header :data:`l4acados._compat.C_COMPAT_HEADER` (the acados C API as macros) is
    always there. A cache entry that fails to load is removed and rebuilt once, with a
    warning. Returns ``(solver, info)``: an ``AcadosOcpSolverCython`` or
    ``AcadosOcpSolver``.

    ``use_cython``: ``True`` the Cython interface (compiles acados' Cython wrapper, ~5-10x the
    build time of the rest; ~1 µs per ``get``/``set``), ``False`` ctypes (2-15 µs per call);
    ``None`` means ctypes, the interface of a solver driven through a custom update (the
    controllers' exchange: :func:`l4acados._exchange.exchange_call` calls it as
    cheaply as Cython does).
    """
    use_cython = bool(use_cython)  # None: ctypes
    ocp = copy.deepcopy(ocp)
    _compat.make_consistent(ocp, "ocp")
    files = {_compat.C_COMPAT_HEADER: _compat.c_compat_header(), **dict(extra_files or {})}
    return _build_and_load(ocp, kind="ocp", use_cython=use_cython, cache_dir=cache_dir,
                           extra_files=files, load=_load)


def build_sim_solver(sim: Any, *, use_cython: bool | None = True,
                     cache_dir: str | os.PathLike | None = None) -> tuple[Any, BuildInfo]:
    """Generate, compile (or reuse) and load an acados integrator for ``sim``.

    ``use_cython``: ``True`` or ``None`` the Cython interface (an integrator is called from
    Python, several ``set``/``get`` per call: Cython's ~1 µs per call pays), ``False`` ctypes.
    """
    use_cython = use_cython is None or bool(use_cython)
    sim = copy.deepcopy(sim)
    # dims are made consistent inside generate; do it first so they enter the key
    _compat.make_consistent(sim, "sim")
    return _build_and_load(sim, kind="sim", use_cython=use_cython, cache_dir=cache_dir,
                           extra_files={}, load=_load)


def cache_size(cache_dir: str | os.PathLike | None = None) -> tuple[int, int]:
    """``(number of solver entries, bytes)`` in the build cache."""
    solvers = cache_root(cache_dir) / "solvers"
    if not solvers.is_dir():
        return 0, 0
    entries = [p for p in solvers.iterdir() if p.is_dir()]
    size = sum(f.stat().st_size for p in entries for f in p.rglob("*") if f.is_file())
    return len(entries), size


def clear_cache(cache_dir: str | os.PathLike | None = None) -> int:
    """Remove every built solver from the cache; returns how many entries were removed."""
    solvers = cache_root(cache_dir) / "solvers"
    if not solvers.is_dir():
        return 0
    n = 0
    for p in sorted(solvers.iterdir()):
        if p.is_dir():
            shutil.rmtree(p, ignore_errors=True)
            n += 1
        elif p.suffix == ".lock":
            p.unlink(missing_ok=True)
    return n
