"""``l4acados info`` and ``l4acados cache``: what l4acados runs on, and its build cache.

``l4acados info`` prints the versions and locations of acados (which installation, OpenMP,
renderer), casadi, torch, gpytorch, jax, the cache folder and its size; ``--json`` prints
the same as one JSON object for bug reports. A broken acados is reported, not raised.
The optional packages are found without importing them (their metadata and location:
``l4acados info`` takes well under a second); ``--import`` imports each (seconds for torch
and jax) to check that it works and reports torch's CUDA and thread count.
``l4acados cache clear`` removes every built solver from the cache.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.metadata
import importlib.util
import json
import sys
from pathlib import Path
from typing import Any

__all__ = ["collect", "main"]


_OPTIONAL = ("casadi", "numpy", "torch", "gpytorch", "jax", "l4casadi", "ray")


def _package(name: str, *, do_import: bool = False) -> dict[str, Any]:
    """Version and location of ``name``; imported only with ``do_import``."""
    if do_import:
        try:
            module = importlib.import_module(name)
        except Exception as exc:  # missing or broken: say which
            return {"installed": False, "error": f"{type(exc).__name__}: {exc}"}
        location = str(Path(getattr(module, "__file__", "") or "").parent)
        version = getattr(module, "__version__", None)
    else:
        try:
            spec = importlib.util.find_spec(name)
        except (ImportError, ValueError) as exc:
            return {"installed": False, "error": f"{type(exc).__name__}: {exc}"}
        if spec is None:
            return {"installed": False, "error": f"no module named {name!r}"}
        if spec.submodule_search_locations:
            location = str(Path(list(spec.submodule_search_locations)[0]))
        else:
            location = str(Path(spec.origin or "").parent)
        version = None
    if version is None:
        try:
            version = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            version = "unknown"
    return {"installed": True, "version": str(version), "location": location}


def collect(cache_dir: str | None = None, *, do_import: bool = False) -> dict[str, Any]:
    """Everything ``l4acados info`` reports, as a JSON-serialisable dict (``do_import``:
    import every optional package, and report torch's CUDA and threads)."""
    from l4acados import __version__
    from l4acados._acados import acados, cache_root
    from l4acados.build import cache_size
    from l4acados.errors import L4acadosError

    info: dict[str, Any] = {"l4acados": {"version": __version__,
                                         "location": str(Path(__file__).parent)},
                            "python": sys.version.split()[0],
                            "executable": sys.executable}
    try:
        inst = acados()
        info["acados"] = {"ok": True, **inst.as_dict()}
        from l4acados import _compat

        info["acados"]["batch_solver"] = _compat.has_batch_solver()
    except L4acadosError as exc:
        info["acados"] = {"ok": False, "error": str(exc)}
    for name in _OPTIONAL:
        info[name] = _package(name, do_import=do_import)
    if do_import and info["torch"].get("installed"):
        import torch

        info["torch"]["cuda"] = bool(torch.cuda.is_available())
        info["torch"]["threads"] = torch.get_num_threads()
    root = cache_root(cache_dir)
    entries, size = cache_size(cache_dir)
    info["cache"] = {"folder": str(root), "solvers": entries, "bytes": size}
    return info


def _human(n: int) -> str:
    size = float(n)
    for unit in ("B", "KiB", "MiB", "GiB"):
        if size < 1024 or unit == "GiB":
            return f"{size:.1f} {unit}" if unit != "B" else f"{int(size)} B"
        size /= 1024
    return f"{n} B"


def _text(info: dict[str, Any]) -> str:
    lines = [f"l4acados {info['l4acados']['version']} ({info['l4acados']['location']})",
             f"python   {info['python']} ({info['executable']})"]
    a = info["acados"]
    if a["ok"]:
        lines += [f"acados   {a['kind']} build, version {a['version']}, "
                  f"{'OpenMP' if a['openmp'] else 'no OpenMP'}, batch solver "
                  f"{'yes' if a['batch_solver'] else 'no'}",
                  f"         root {a['root']}",
                  f"         lib {a['lib_dir']}",
                  f"         acados_template {a['template_version']} ({a['template_dir']})",
                  f"         renderer {a['renderer_version']} ({a['tera_path']})"]
    else:
        lines.append(f"acados   NOT USABLE: {a['error']}")
    for name in _OPTIONAL:
        p = info[name]
        if p["installed"]:
            extra = ""
            if name == "torch" and "cuda" in p:
                extra = f", CUDA {'yes' if p['cuda'] else 'no'}, {p['threads']} threads"
            lines.append(f"{name:<8} {p['version']} ({p['location']}{extra})")
        else:
            lines.append(f"{name:<8} not installed ({p['error']})")
    c = info["cache"]
    lines.append(f"cache    {c['folder']}: {c['solvers']} solvers, {_human(c['bytes'])}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="l4acados info",
                                 description="versions and locations of what l4acados uses")
    ap.add_argument("--json", action="store_true", help="one JSON object (for bug reports)")
    ap.add_argument("--cache-dir", default=None, help="build cache folder (default: "
                    "$L4ACADOS_CACHE_DIR, else per user)")
    ap.add_argument("--import", dest="do_import", action="store_true",
                    help="import every package to check it works, and report torch's CUDA "
                    "and threads (slower: seconds)")
    args = ap.parse_args(argv)
    info = collect(args.cache_dir, do_import=args.do_import)
    sys.stdout.write((json.dumps(info, indent=2) if args.json else _text(info)) + "\n")
    return 0 if info["acados"]["ok"] else 1


def cache_main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="l4acados cache", description="the solver build cache")
    sub = ap.add_subparsers(dest="action", required=True)
    clear = sub.add_parser("clear", help="remove every built solver")
    clear.add_argument("--cache-dir", default=None,
                       help="build cache folder (default: $L4ACADOS_CACHE_DIR, else per user)")
    show = sub.add_parser("info", help="where the cache is and how big")
    show.add_argument("--cache-dir", default=None,
                      help="build cache folder (default: $L4ACADOS_CACHE_DIR, else per user)")
    args = ap.parse_args(argv)
    from l4acados._acados import cache_root
    from l4acados.build import cache_size, clear_cache

    root = cache_root(args.cache_dir)
    if args.action == "clear":
        n = clear_cache(args.cache_dir)
        sys.stdout.write(f"removed {n} cached solver(s) from {root / 'solvers'}\n")
        return 0
    entries, size = cache_size(args.cache_dir)
    sys.stdout.write(f"{root}: {entries} solvers, {_human(size)}\n")
    return 0
