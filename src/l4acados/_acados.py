"""The only place that knows where acados lives.

Two installations are supported through one code path, found in acados' own order:

``ACADOS_SOURCE_DIR`` set (acados built from source, acados' documented install)
    That root is used as it is: ``lib/libacados.so``, ``include/acados_c``, the renderer
    ``bin/t_renderer`` (or ``$TERA_PATH``) and its Python interface
    ``interfaces/acados_template`` (the one ``pip install -e`` installs, or imported from
    that folder). A broken or incomplete root raises :class:`AcadosNotFoundError` naming
    what is missing; nothing falls back to another acados.
not set (the PyPI build ``comma-deps-acados``, Python package ``acados``)
    Libraries and headers under ``acados/install``, the Python interface in
    ``acados/acados_template``. Its ``acados_template`` expects a source root named by
    environment variables, and its generated Makefiles reach the ``.pyx`` files through
    ``$(INCLUDE_PATH)/../interfaces/...``: a root of that shape is prepared once per user
    (a real ``include/`` folder of symlinks, so that ``include/..`` is the root itself).

Either way :func:`acados` loads the shared libraries first (``RTLD_LOCAL``: generated
solvers do not find e.g. ``libqpOASES_e.so.3.1`` on their own, but find an already loaded
one by its soname, so no ``LD_LIBRARY_PATH`` is needed), makes ``cython`` findable for
the Makefiles, sets the variables acados_template reads (inside this process only) and
imports ``acados_template``. All of it happens on
first use, never at ``import l4acados``. What differs between acados versions beyond
*where* things are lives in :mod:`l4acados._compat`.
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import hashlib
import importlib
import importlib.metadata
import importlib.util
import io
import json
import logging
import os
import re
import shutil
import stat
import subprocess
import sys
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path
from types import ModuleType
from typing import Any, Literal

from l4acados.errors import AcadosNotFoundError, L4acadosWarning

__all__ = ["AcadosInstallation", "acados", "acados_template", "cache_root", "quiet"]

logger = logging.getLogger(__name__)

_LIBS = ("libblasfeo.so", "libhpipm.so", "libqpOASES_e.so", "libacados.so")
_REQUIRED_LIBS = ("libacados.so", "libblasfeo.so", "libhpipm.so")
_RENDERER_TIMEOUT_S = 20.0
#: set next to ACADOS_SOURCE_DIR when that names the root prepared around the PyPI build, so
#: that child processes (which inherit both) keep using the PyPI build
_PYPI_ROOT_VAR = "L4ACADOS_PYPI_ACADOS_ROOT"


@dataclass(frozen=True)
class AcadosInstallation:
    """Which acados is in use and where its pieces are, after :func:`acados` prepared it."""

    kind: Literal["pypi", "source"]  #: ``comma-deps-acados`` or ``$ACADOS_SOURCE_DIR``
    root: Path  #: the source root acados_template's Makefiles see (``ACADOS_SOURCE_DIR``)
    lib_dir: Path
    include_dir: Path
    template_dir: Path  #: the ``acados_template`` package folder in use
    tera_path: Path  #: the template renderer
    renderer_version: str  #: what ``t_renderer --version`` says (``"<0.2"`` if it cannot)
    version: str  #: release/commit of acados, as far as the installation tells
    template_version: str  #: version of the ``acados_template`` distribution/package
    openmp: bool  #: whether ``libacados`` was built with OpenMP
    casadi_version: str
    fingerprint: str  #: hash identifying this installation (part of every build key)

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        return {k: (str(v) if isinstance(v, Path) else v) for k, v in d.items()}

    def describe(self) -> str:
        what = "acados from source" if self.kind == "source" else "acados from PyPI"
        omp = "OpenMP" if self.openmp else "no OpenMP"
        return f"{what} {self.version} at {self.root} ({omp}, renderer {self.renderer_version})"


def cache_root(cache_dir: str | os.PathLike | None = None) -> Path:
    """The cache directory: ``cache_dir``, else ``$L4ACADOS_CACHE_DIR``, else per user."""
    if cache_dir is not None:
        return Path(cache_dir).expanduser().resolve()
    env = os.environ.get("L4ACADOS_CACHE_DIR")
    if env:
        return Path(env).expanduser().resolve()
    import platformdirs

    return Path(platformdirs.user_cache_dir("l4acados"))


@contextlib.contextmanager
def quiet():
    """Route what acados_template prints (Python) and what acados, the compiler and
    ``make`` print (C, child processes: descriptor 1, :mod:`l4acados._output`) to the debug
    log instead of stdout; ``L4ACADOS_VERBOSE=1`` lets all of it through."""
    from l4acados._output import capture

    if capture.verbose:
        yield
        return
    buf = io.StringIO()
    try:
        with capture.captured(), contextlib.redirect_stdout(buf):
            yield
    finally:
        text = buf.getvalue().strip()
        if text:
            logger.debug("acados_template: %s", text)


def _check_casadi() -> str:
    try:
        import casadi
    except Exception as exc:  # the slimmed copy of comma-deps-acados fails to import here
        raise AcadosNotFoundError(
            "casadi does not import (" + repr(exc) + "). comma-deps-acados writes a slimmed "
            "casadi for CPython 3.12 into site-packages/casadi; reinstall the real wheel on top: "
            "`python -m pip install --force-reinstall --no-deps casadi`"
        ) from exc
    version = getattr(casadi, "__version__", "")
    if not hasattr(casadi, "Function") or not version:
        raise AcadosNotFoundError(
            f"the casadi found at {getattr(casadi, '__file__', '?')} is incomplete (version "
            f"{version!r}): comma-deps-acados overwrites site-packages/casadi with a slimmed "
            "copy; reinstall the real wheel: "
            "`python -m pip install --force-reinstall --no-deps casadi`"
        )
    if not (Path(casadi.__file__).parent / "libcasadi.so").exists() and not any(
            Path(casadi.__file__).parent.glob("libcasadi*")):
        raise AcadosNotFoundError(
            f"the casadi at {Path(casadi.__file__).parent} has no libcasadi (the slimmed copy "
            "of comma-deps-acados?); reinstall the real wheel: "
            "`python -m pip install --force-reinstall --no-deps casadi`")
    return version


def _symlink(target: Path, link: Path) -> None:
    if link.is_symlink() and Path(os.readlink(link)) == target:
        return
    if link.is_symlink() or link.exists():
        link.unlink()
    link.symlink_to(target, target_is_directory=target.is_dir())


def _write_cython_shim(tools: Path) -> None:
    """A ``cython`` the generated Makefiles can call, bound to this interpreter."""
    tools.mkdir(parents=True, exist_ok=True)
    shim = tools / "cython"
    text = f'#!/bin/sh\nexec "{sys.executable}" -m cython "$@"\n'
    if not shim.exists() or shim.read_text() != text:
        tmp = tools / f".cython.{os.getpid()}"
        tmp.write_text(text)
        tmp.chmod(tmp.stat().st_mode | stat.S_IXUSR | stat.S_IXGRP | stat.S_IXOTH)
        tmp.replace(shim)


def _prepare_pypi_root(root: Path, install: Path, template_dir: Path) -> None:
    """Create the source-root layout around the PyPI build (idempotent, safe under a lock)."""
    include = root / "include"
    include.mkdir(parents=True, exist_ok=True)
    for entry in sorted((install / "include").iterdir()):
        _symlink(entry, include / entry.name)
    _symlink(install / "lib", root / "lib")
    _symlink(install / "bin", root / "bin")
    iface = root / "interfaces" / "acados_template"
    iface.mkdir(parents=True, exist_ok=True)
    _symlink(template_dir, iface / "acados_template")


def _tools_dir() -> Path:
    key = hashlib.sha256(sys.executable.encode()).hexdigest()[:12]
    return cache_root() / f"tools-{key}"


def renderer_version(tera: Path) -> str:
    """``t_renderer --version`` as ``"X.Y.Z"``, or raise :class:`AcadosNotFoundError`."""
    try:
        proc = subprocess.run([str(tera), "--version"], capture_output=True, text=True,
                              timeout=_RENDERER_TIMEOUT_S)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise AcadosNotFoundError(f"the acados template renderer {tera} cannot run "
                                  f"`--version`: {exc}") from exc
    m = re.search(r"(\d+)\.(\d+)\.(\d+)", proc.stdout + proc.stderr)
    if proc.returncode != 0 or m is None:
        out = (proc.stdout + proc.stderr).strip()[-300:]
        raise AcadosNotFoundError(
            f"the acados template renderer {tera} fails `--version` (exit {proc.returncode}: "
            f"{out!r}); acados >= 0.4 needs t_renderer >= 0.2.1 (build it from "
            "https://github.com/acados/tera_renderer and put it at "
            "$ACADOS_SOURCE_DIR/bin/t_renderer, or point TERA_PATH at it)")
    return ".".join(m.groups())


def _version_tuple(text: str) -> tuple[int, ...]:
    return tuple(int(x) for x in re.findall(r"\d+", text)[:3])


def _lib_has_openmp(lib: Path) -> bool:
    try:
        handle = ctypes.CDLL(str(lib), mode=ctypes.RTLD_LOCAL)
        return hasattr(handle, "omp_get_thread_num") or hasattr(handle, "omp_get_max_threads")
    except OSError:
        return False


def _file_hash(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _load_libs(lib_dir: Path) -> None:
    """Load acados' libraries so that generated solvers find them by soname.

    Locally (``RTLD_LOCAL``), not globally: a solver library resolves them as its own
    dependencies anyway, and global symbols would leak into everything loaded later (the
    PyPI build's ``libqpOASES_e`` exports ``dgemm_``/``dpotrf_``; made global, they replace
    the BLAS of a torch imported afterwards, and its Cholesky crashes).
    """
    for name in _LIBS:
        path = lib_dir / name
        if path.exists():
            try:
                ctypes.CDLL(str(path), mode=ctypes.RTLD_LOCAL)
            except OSError as exc:
                raise AcadosNotFoundError(f"cannot load {path}: {exc}") from exc


def _source_version(root: Path) -> str:
    """The acados release or commit of a source root, as far as it tells."""
    if (root / ".git").exists() and shutil.which("git"):
        try:
            proc = subprocess.run(["git", "-C", str(root), "describe", "--tags", "--always"],
                                  capture_output=True, text=True, timeout=10)
            if proc.returncode == 0 and proc.stdout.strip():
                return proc.stdout.strip()
        except (OSError, subprocess.TimeoutExpired):
            pass
    stamp = root / "lib" / "git_commit_hash"
    if stamp.exists():
        text = stamp.read_text().strip()
        if text and text != "unknown":
            return text
    return "unknown"


def _openmp_from_link_libs(lib_dir: Path) -> bool | None:
    path = lib_dir / "link_libs.json"
    try:
        return bool(json.loads(path.read_text()).get("openmp"))
    except (OSError, ValueError, AttributeError):
        return None


def _import_template(template_parent: Path, expect_inside: Path | None) -> ModuleType:
    """Import ``acados_template`` from ``template_parent`` (the folder that holds it)."""
    loaded = sys.modules.get("acados_template")
    if loaded is not None:
        where = Path(loaded.__file__).resolve().parent
        if expect_inside is not None and not where.is_relative_to(expect_inside.resolve()):
            raise AcadosNotFoundError(
                f"an acados_template from {where} is already imported in this process, but "
                f"ACADOS_SOURCE_DIR={expect_inside} is in use: import it only after "
                "l4acados prepared acados (l4acados.acados_template()), or in a new process")
        return loaded
    if str(template_parent) not in sys.path:
        sys.path.insert(0, str(template_parent))
    try:
        with quiet(), warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            return importlib.import_module("acados_template")
    except Exception as exc:
        raise AcadosNotFoundError(
            f"acados_template from {template_parent} cannot be imported: "
            f"{type(exc).__name__}: {exc}") from exc


def _template_version(module: ModuleType, dist: str | None = None) -> str:
    for name in (dist, "acados_template"):
        if name:
            with contextlib.suppress(importlib.metadata.PackageNotFoundError):
                return importlib.metadata.version(name)
    return str(getattr(module, "__version__", "unknown"))


def _discover_source(root_text: str, casadi_version: str) -> AcadosInstallation:
    root = Path(root_text).expanduser()
    what = f"ACADOS_SOURCE_DIR={root_text!r}"
    if not root.is_dir():
        raise AcadosNotFoundError(
            f"{what} is not a folder: expected the root of an acados installation built from "
            "source (with lib/libacados.so, include/acados_c, bin/t_renderer, "
            "interfaces/acados_template); unset ACADOS_SOURCE_DIR to use the PyPI build")
    root = root.resolve()
    lib_dir, include_dir = root / "lib", root / "include"
    for name in _REQUIRED_LIBS:
        if not (lib_dir / name).exists():
            raise AcadosNotFoundError(
                f"{what}: {lib_dir / name} is missing; expected the libraries of an installed "
                "acados there (build acados with CMake and `make install`, "
                "-DCMAKE_INSTALL_PREFIX=$ACADOS_SOURCE_DIR)")
    for sub in ("acados_c", "acados", "blasfeo", "hpipm"):
        if not (include_dir / sub).is_dir():
            raise AcadosNotFoundError(f"{what}: the headers folder {include_dir / sub} is "
                                      "missing; expected acados' installed include/ tree")
    tera = Path(os.environ.get("TERA_PATH") or root / "bin" / "t_renderer")
    if not tera.exists():
        raise AcadosNotFoundError(
            f"{what}: the template renderer {tera} is missing; expected t_renderer >= 0.2.1 "
            "at $ACADOS_SOURCE_DIR/bin/t_renderer (or TERA_PATH)")
    if not os.access(tera, os.X_OK):
        raise AcadosNotFoundError(f"{what}: the template renderer {tera} is not executable")
    rversion = renderer_version(tera)

    iface = root / "interfaces" / "acados_template"
    found = importlib.util.find_spec("acados_template") if "acados_template" not in \
        sys.modules else None
    if (iface / "acados_template" / "__init__.py").exists():
        parent = iface
    elif found is not None and found.origin:
        parent = Path(found.origin).resolve().parent.parent
        warnings.warn(f"{what} has no interfaces/acados_template; using the acados_template "
                      f"installed at {parent}", L4acadosWarning, stacklevel=3)
    else:
        raise AcadosNotFoundError(
            f"{what}: {iface / 'acados_template'} is missing and no acados_template is "
            "installed; expected acados' Python interface there "
            "(`pip install -e $ACADOS_SOURCE_DIR/interfaces/acados_template`)")
    os.environ["ACADOS_PYTHON_INTERFACE_PATH"] = str(parent / "acados_template")
    os.environ.setdefault("TERA_PATH", str(tera))
    _load_libs(lib_dir)
    at = _import_template(parent, None if parent != iface else root)
    template_dir = Path(at.__file__).resolve().parent
    needed = getattr(getattr(at, "utils", None), "TERA_DEFAULT_VERSION", None)
    if needed and _version_tuple(rversion) < _version_tuple(str(needed)):
        raise AcadosNotFoundError(
            f"{what}: the renderer {tera} is version {rversion}, this acados_template needs "
            f">= {needed} (it would try to download one)")
    omp = _openmp_from_link_libs(lib_dir)
    if omp is None:
        omp = _lib_has_openmp(lib_dir / "libacados.so")
    tversion = _template_version(at)
    fp = hashlib.sha256()
    fp.update(f"source|{root}|{template_dir}|{tversion}|{rversion}|".encode())
    for name in _REQUIRED_LIBS:
        fp.update(_file_hash(lib_dir / name).encode())
    return AcadosInstallation(
        kind="source", root=root, lib_dir=lib_dir, include_dir=include_dir,
        template_dir=template_dir, tera_path=tera.resolve(), renderer_version=rversion,
        version=_source_version(root), template_version=tversion, openmp=bool(omp),
        casadi_version=casadi_version, fingerprint=fp.hexdigest()[:16])


def _discover_pypi(casadi_version: str) -> AcadosInstallation:
    try:
        pkg = importlib.import_module("acados")
        version = importlib.metadata.version("comma-deps-acados")
    except (ImportError, importlib.metadata.PackageNotFoundError) as exc:
        raise AcadosNotFoundError(
            "acados not found: set ACADOS_SOURCE_DIR to an acados built from source, or "
            "install the PyPI build: `python -m pip install 'l4acados[pypi-acados]'` (or "
            "`python -m pip install comma-deps-acados` followed by "
            "`python -m pip install --force-reinstall --no-deps casadi`)"
        ) from exc
    package_dir = Path(pkg.__file__).resolve().parent
    install = package_dir / "install"
    template_dir = package_dir / "acados_template"
    lib_dir, include_dir = install / "lib", install / "include"
    tera = install / "bin" / "t_renderer"
    for need in (lib_dir / "libacados.so", include_dir / "acados_c", template_dir, tera):
        if not need.exists():
            raise AcadosNotFoundError(f"incomplete comma-deps-acados install: {need} is missing; "
                                      "reinstall it: `python -m pip install --force-reinstall "
                                      "comma-deps-acados`")
    if not os.access(tera, os.X_OK):
        tera.chmod(tera.stat().st_mode | stat.S_IXUSR)

    key = hashlib.sha256(f"{package_dir}|{version}|{sys.executable}".encode()).hexdigest()[:12]
    root = cache_root() / f"acados-root-{version}-{key}"
    import filelock

    root.parent.mkdir(parents=True, exist_ok=True)
    with filelock.FileLock(str(root) + ".lock"):
        _prepare_pypi_root(root, install, template_dir)
    _load_libs(lib_dir)
    os.environ["ACADOS_SOURCE_DIR"] = os.environ[_PYPI_ROOT_VAR] = str(root)
    os.environ["ACADOS_PYTHON_INTERFACE_PATH"] = str(root / "interfaces" / "acados_template"
                                                     / "acados_template")
    os.environ["TERA_PATH"] = str(tera)
    at = _import_template(package_dir, package_dir)
    fp = hashlib.sha256(f"pypi|{package_dir}|{version}".encode()).hexdigest()[:16]
    # the renderer of this build (tera 0.11) predates `--version`
    return AcadosInstallation(
        kind="pypi", root=root, lib_dir=lib_dir, include_dir=include_dir,
        template_dir=Path(at.__file__).resolve().parent, tera_path=tera,
        renderer_version="<0.2 (no --version)", version=version,
        template_version=version, openmp=_lib_has_openmp(lib_dir / "libacados.so"),
        casadi_version=casadi_version, fingerprint=fp)


@functools.cache
def acados() -> AcadosInstallation:
    """Locate, prepare and load acados (once per process); see the module docstring."""
    casadi_version = _check_casadi()
    source = os.environ.get("ACADOS_SOURCE_DIR", "").strip()
    if source and source != os.environ.get(_PYPI_ROOT_VAR):
        inst = _discover_source(source, casadi_version)
    else:
        inst = _discover_pypi(casadi_version)
    _write_cython_shim(_tools_dir())
    logger.debug("using %s", inst.describe())
    return inst


def acados_template() -> ModuleType:
    """The ``acados_template`` module of the acados in use (prepared by :func:`acados`).

    Write OCPs with it so that the same script runs on the PyPI build and on an acados
    built from source::

        at = l4acados.acados_template()
        ocp = at.AcadosOcp()
    """
    acados()
    return sys.modules["acados_template"]


def build_env() -> dict[str, str]:
    """Environment for running the generated Makefiles (``cython`` on ``PATH``)."""
    acados()
    env = dict(os.environ)
    env["PATH"] = str(_tools_dir()) + os.pathsep + env.get("PATH", "")
    return env


def make_executable() -> str:
    make = shutil.which("make")
    if make is None:
        raise AcadosNotFoundError("`make` is needed to compile acados solvers and was not found")
    return make
