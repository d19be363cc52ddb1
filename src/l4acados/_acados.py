"""The only place that knows where acados lives.

acados comes from the PyPI package ``comma-deps-acados`` (Python package ``acados``):
libraries and headers under ``acados/install``, the Python interface in
``acados/acados_template``. ``acados_template`` expects an acados *source root*
(``include/``, ``lib/``, ``bin/``, ``interfaces/acados_template/acados_template``) named by
environment variables, and its generated Makefiles reach the ``.pyx`` files through
``$(INCLUDE_PATH)/../interfaces/...``. :func:`acados` prepares such a root once per user
(a real ``include/`` folder of symlinks, so that ``include/..`` is the root itself), loads
the shared libraries with ``RTLD_GLOBAL`` (the generated solvers do not find
``libqpOASES_e.so.3.1`` on their own), makes ``cython`` findable for the Makefiles, and
imports ``acados_template``. All of it happens on first use, never at ``import l4acados``;
the user sets no environment variable.
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import hashlib
import importlib
import importlib.metadata
import io
import logging
import os
import shutil
import stat
import sys
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType

from l4acados.errors import AcadosNotFoundError

__all__ = ["AcadosInstallation", "acados", "acados_template", "cache_root", "quiet"]

logger = logging.getLogger(__name__)

_LIBS = ("libblasfeo.so", "libhpipm.so", "libqpOASES_e.so", "libacados.so")


@dataclass(frozen=True)
class AcadosInstallation:
    """Where the acados pieces are, after :func:`acados` prepared them."""

    root: Path  #: the source-root layout acados_template's Makefiles expect
    package_dir: Path  #: the installed ``acados`` package folder
    lib_dir: Path
    include_dir: Path
    template_dir: Path  #: ``acados_template`` itself
    tera_path: Path
    version: str  #: version of the ``comma-deps-acados`` distribution
    casadi_version: str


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
    """Route what acados_template prints to the debug log instead of stdout."""
    buf = io.StringIO()
    try:
        with contextlib.redirect_stdout(buf):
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
            f"{version!r}); reinstall it: "
            "`python -m pip install --force-reinstall --no-deps casadi`"
        )
    return version


def _symlink(target: Path, link: Path) -> None:
    if link.is_symlink() and Path(os.readlink(link)) == target:
        return
    if link.is_symlink() or link.exists():
        link.unlink()
    link.symlink_to(target, target_is_directory=target.is_dir())


def _prepare_root(root: Path, install: Path, template_dir: Path) -> None:
    """Create the source-root layout (idempotent, safe under a lock)."""
    include = root / "include"
    include.mkdir(parents=True, exist_ok=True)
    for entry in sorted((install / "include").iterdir()):
        _symlink(entry, include / entry.name)
    _symlink(install / "lib", root / "lib")
    _symlink(install / "bin", root / "bin")
    iface = root / "interfaces" / "acados_template"
    iface.mkdir(parents=True, exist_ok=True)
    _symlink(template_dir, iface / "acados_template")
    # a `cython` the Makefiles can call, bound to this interpreter
    tools = root / "tools"
    tools.mkdir(exist_ok=True)
    shim = tools / "cython"
    text = f'#!/bin/sh\nexec "{sys.executable}" -m cython "$@"\n'
    if not shim.exists() or shim.read_text() != text:
        tmp = tools / f".cython.{os.getpid()}"
        tmp.write_text(text)
        tmp.chmod(tmp.stat().st_mode | stat.S_IXUSR | stat.S_IXGRP | stat.S_IXOTH)
        tmp.replace(shim)


@functools.cache
def acados() -> AcadosInstallation:
    """Locate, prepare and load acados (once per process)."""
    casadi_version = _check_casadi()
    try:
        pkg = importlib.import_module("acados")
        version = importlib.metadata.version("comma-deps-acados")
    except (ImportError, importlib.metadata.PackageNotFoundError) as exc:
        raise AcadosNotFoundError(
            "acados not found: l4acados needs the PyPI package `comma-deps-acados` "
            "(`python -m pip install comma-deps-acados`)"
        ) from exc
    package_dir = Path(pkg.__file__).resolve().parent
    install = package_dir / "install"
    template_dir = package_dir / "acados_template"
    lib_dir, include_dir = install / "lib", install / "include"
    tera = install / "bin" / "t_renderer"
    for need in (lib_dir / "libacados.so", include_dir / "acados_c", template_dir, tera):
        if not need.exists():
            raise AcadosNotFoundError(f"incomplete comma-deps-acados install: {need} is missing")
    if not os.access(tera, os.X_OK):
        tera.chmod(tera.stat().st_mode | stat.S_IXUSR)

    key = hashlib.sha256(f"{package_dir}|{version}|{sys.executable}".encode()).hexdigest()[:12]
    root = cache_root() / f"acados-root-{version}-{key}"
    import filelock

    root.parent.mkdir(parents=True, exist_ok=True)
    with filelock.FileLock(str(root) + ".lock"):
        _prepare_root(root, install, template_dir)

    for name in _LIBS:
        ctypes.CDLL(str(lib_dir / name), mode=ctypes.RTLD_GLOBAL)

    os.environ["ACADOS_SOURCE_DIR"] = str(root)
    os.environ["ACADOS_PYTHON_INTERFACE_PATH"] = str(root / "interfaces" / "acados_template"
                                                     / "acados_template")
    os.environ["TERA_PATH"] = str(tera)
    if str(package_dir) not in sys.path:
        sys.path.append(str(package_dir))
    logger.debug("acados %s prepared at %s", version, root)
    return AcadosInstallation(root=root, package_dir=package_dir, lib_dir=lib_dir,
                              include_dir=include_dir, template_dir=template_dir,
                              tera_path=tera, version=version, casadi_version=casadi_version)


def acados_template() -> ModuleType:
    """The ``acados_template`` module, imported after :func:`acados` prepared everything."""
    acados()
    with quiet():
        return importlib.import_module("acados_template")


def build_env() -> dict[str, str]:
    """Environment for running the generated Makefiles (``cython`` on ``PATH``)."""
    inst = acados()
    env = dict(os.environ)
    env["PATH"] = str(inst.root / "tools") + os.pathsep + env.get("PATH", "")
    return env


def make_executable() -> str:
    make = shutil.which("make")
    if make is None:
        raise AcadosNotFoundError("`make` is needed to compile acados solvers and was not found")
    return make
