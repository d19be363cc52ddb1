"""Code generation and compilation of acados solvers into a hashed, locked cache.

The only module of l4acados that writes to disk. A solver lives in
``<cache>/solvers/<name>_<key>/`` where ``key`` hashes the full generated problem
description (acados' own JSON view of the OCP, with the CasADi expressions serialized),
the acados version and the interface. Hence

- constructing the same problem again, in this or a new process, reuses the build;
- two different problems with the same model name never collide (the C symbols carry
  the key too: the model is renamed ``<name>_<key[:10]>`` before generation);
- two processes building the same key at once serialize on a file lock, and a build
  counts as present only once its marker file was written last.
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
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from l4acados._acados import acados, acados_template, build_env, cache_root, make_executable, quiet
from l4acados._exchange import MODEL_NAME_PLACEHOLDER
from l4acados.errors import BuildError

__all__ = ["BuildInfo", "build_ocp_solver", "build_sim_solver", "problem_key"]

logger = logging.getLogger(__name__)

_MARKER = "l4acados_build.json"
_FORMAT = "1"  # bump when the build procedure changes


@dataclass(frozen=True)
class BuildInfo:
    """Where a solver was built and whether it came from the cache."""

    directory: Path
    key: str
    model_name: str
    cached: bool
    seconds: float


def _dumpable(obj: Any) -> Any:
    at = acados_template()
    try:
        return at.utils.make_object_json_dumpable(obj)
    except TypeError:
        if hasattr(obj, "__dict__"):
            return dict(vars(obj))
        return repr(obj)


_PATH_FIELDS = {"code_export_directory", "json_file", "acados_include_path", "acados_lib_path",
                "cython_include_dirs", "shared_lib_ext"}


def _description(obj: Any, layout: Mapping[str, Any]) -> dict[str, Any]:
    """acados' dict view of an ``AcadosOcp``/``AcadosSim`` (as its JSON dump builds it)."""
    at = acados_template()
    d = dict(obj.__dict__)
    for struct, v in layout.items():
        if isinstance(v, dict) and hasattr(obj, struct):
            d[struct] = dict(getattr(obj, struct).__dict__)
    d = at.utils.format_class_dict(d)
    return {k: v for k, v in d.items() if k not in _PATH_FIELDS}


def problem_key(obj: Any, *, kind: Literal["ocp", "sim"], interface: str,
                extra: Mapping[str, str] | None = None) -> str:
    """SHA-256 over the problem description, the acados version and ``extra`` sources."""
    at = acados_template()
    layout = at.utils.get_ocp_nlp_layout() if kind == "ocp" else _sim_layout()
    desc = _description(obj, layout)
    h = hashlib.sha256()
    h.update(json.dumps(desc, default=_dumpable, sort_keys=True).encode())
    inst = acados()
    h.update(f"|{kind}|{interface}|{inst.version}|{inst.casadi_version}|{_FORMAT}".encode())
    for name in sorted(extra or {}):
        h.update(f"|{name}|".encode() + extra[name].encode())
    return h.hexdigest()


def _sim_layout() -> dict[str, Any]:
    at = acados_template()
    path = Path(at.__file__).parent / "acados_sim_layout.json"
    return json.loads(path.read_text())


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
    spec = importlib.util.spec_from_file_location(module_name, path)
    if spec is None or spec.loader is None:
        raise BuildError(f"cannot load the compiled interface {path}")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _cached_build(obj: Any, *, kind: Literal["ocp", "sim"], use_cython: bool,
                  cache_dir: str | os.PathLike | None, extra_files: Mapping[str, str],
                  generate) -> BuildInfo:
    inst = acados()
    interface = "cython" if use_cython else "ctypes"
    key = problem_key(obj, kind=kind, interface=interface, extra=extra_files)
    base_name = obj.model.name
    name = f"{base_name}_{key[:10]}"
    solvers = cache_root(cache_dir) / "solvers"
    directory = solvers / f"{name}_{kind}_{interface}"
    marker = directory / _MARKER
    t0 = time.perf_counter()
    obj.code_export_directory = str(directory)
    if marker.exists():
        obj.model.name = name
        return BuildInfo(directory, key, name, True, time.perf_counter() - t0)
    import filelock

    solvers.mkdir(parents=True, exist_ok=True)
    with filelock.FileLock(str(directory) + ".lock"):
        obj.model.name = name
        if marker.exists():  # built by another process while we waited
            return BuildInfo(directory, key, name, True, time.perf_counter() - t0)
        if directory.exists():
            shutil.rmtree(directory)
        directory.mkdir(parents=True)
        for fname, text in extra_files.items():
            (directory / fname).write_text(text.replace(MODEL_NAME_PLACEHOLDER, name))
        if kind == "ocp":
            obj.acados_include_path = str(inst.root / "include")
            obj.acados_lib_path = str(inst.root / "lib")
        json_file = directory / f"acados_{kind}.json"
        try:
            with _restore_cwd(), quiet():
                generate(obj, str(json_file))
        except Exception as exc:
            raise BuildError(f"acados code generation failed for model {base_name!r}: "
                             f"{type(exc).__name__}: {exc}") from exc
        target = f"{kind}_cython" if use_cython else f"{kind}_shared_lib"
        _run_make(directory, target)
        elapsed = time.perf_counter() - t0
        meta = {"key": key, "kind": kind, "interface": interface, "model": name,
                "acados": inst.version, "seconds": elapsed}
        tmp = directory / (_MARKER + ".tmp")
        tmp.write_text(json.dumps(meta, indent=2))
        tmp.replace(marker)
        logger.info("built %s solver %s in %.1f s", kind, name, elapsed)
        return BuildInfo(directory, key, name, False, elapsed)


def build_ocp_solver(ocp: Any, *, use_cython: bool = True,
                     cache_dir: str | os.PathLike | None = None,
                     extra_files: Mapping[str, str] | None = None) -> tuple[Any, BuildInfo]:
    """Generate, compile (or reuse) and load an acados OCP solver for ``ocp``.

    ``ocp`` is deep-copied; the caller's object is not modified. ``extra_files`` maps file
    names to sources written into the code export directory before generation (e.g. a
    custom update function); they enter the cache key as given, and the placeholder
    ``@L4A_MODEL_NAME@`` in them is replaced by the final (hash-suffixed) model name.
    Returns ``(solver, info)``: an ``AcadosOcpSolverCython`` or ``AcadosOcpSolver``.
    """
    at = acados_template()
    ocp = copy.deepcopy(ocp)
    with quiet():
        at.acados_ocp_solver.make_ocp_dims_consistent(ocp)

    def generate(obj, json_file):
        at.AcadosOcpSolver.generate(obj, json_file=json_file)

    info = _cached_build(ocp, kind="ocp", use_cython=use_cython, cache_dir=cache_dir,
                         extra_files=dict(extra_files or {}), generate=generate)
    with quiet():
        if use_cython:
            mod = _load_extension(info.directory / "acados_ocp_solver_pyx.so",
                                  "acados_ocp_solver_pyx")
            solver = mod.AcadosOcpSolverCython(info.model_name,
                                               ocp.solver_options.nlp_solver_type, ocp.dims.N)
        else:
            solver = at.AcadosOcpSolver(ocp, json_file=str(info.directory / "acados_ocp.json"),
                                        build=False, generate=False)
    return solver, info


def build_sim_solver(sim: Any, *, use_cython: bool = True,
                     cache_dir: str | os.PathLike | None = None) -> tuple[Any, BuildInfo]:
    """Generate, compile (or reuse) and load an acados integrator for ``sim``."""
    at = acados_template()
    sim = copy.deepcopy(sim)

    def generate(obj, json_file):
        at.AcadosSimSolver.generate(obj, json_file=json_file)

    # dims are made consistent inside generate; do it first so they enter the key
    with quiet():
        at.acados_sim_solver.make_sim_dims_consistent(sim)
    info = _cached_build(sim, kind="sim", use_cython=use_cython, cache_dir=cache_dir,
                         extra_files={}, generate=generate)
    with quiet():
        if use_cython:
            mod = _load_extension(info.directory / "acados_sim_solver_pyx.so",
                                  "acados_sim_solver_pyx")
            solver = mod.AcadosSimSolverCython(info.model_name)
        else:
            solver = at.AcadosSimSolver(sim, json_file=str(info.directory / "acados_sim.json"),
                                        build=False, generate=False)
    return solver, info
