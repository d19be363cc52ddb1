"""Helpers of the benchmark scripts' tests (``tests/test_*_benchmark.py``): load a script as
a module, run it in a process of its own, check the figure it writes."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path
from types import ModuleType

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def load(name: str) -> ModuleType:
    """``benchmarks/<name>.py`` imported as a module (its ``main(argv)`` callable)."""
    spec = importlib.util.spec_from_file_location(name, BENCHMARKS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def run(name: str, *args: str, cwd: Path, timeout: float = 600) -> subprocess.CompletedProcess:
    """``python benchmarks/<name>.py args`` in a process of its own, as users run it (torch
    after acados' libraries in one process can crash: see tests/test_batch_benchmark.py);
    asserts it exits with 0."""
    proc = subprocess.run([sys.executable, str(BENCHMARKS / f"{name}.py"), *args],
                          capture_output=True, text=True, env=dict(os.environ), cwd=cwd,
                          timeout=timeout)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc


def assert_png(path: Path, min_bytes: int = 10_000) -> None:
    """``path`` is a PNG file (its signature) with more than ``min_bytes`` bytes (a figure
    with axes, text and data, not an empty canvas)."""
    assert path.read_bytes()[:8] == PNG_SIGNATURE, f"{path}: not a PNG"
    assert path.stat().st_size > min_bytes, f"{path}: {path.stat().st_size} bytes"
