"""Run ``python -m l4acados ...`` in a subprocess, as a user does, and check its output.

Shared by the tests that run a command's quick mode: one run does both jobs (the
command's own claims, checked by its test, and the command-line contract: exit status,
a table on stdout, no acados C lines on stdout unless ``--verbose``).
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src"
#: what libacados prints on stdout (one line per failed QP, and its other messages)
C_LINE = re.compile(r"^.*(?:QP solver returned error status|^SQP(?:_RTI)?:|^acados:).*$",
                    re.MULTILINE)


def run_cli(args: list[str], cwd: Path, *, env: dict[str, str] | None = None,
            expect_rc: int = 0, timeout: float = 900) -> subprocess.CompletedProcess:
    """``python -m l4acados *args`` from ``cwd``; asserts the exit status and, unless
    ``--verbose``, that stdout carries no acados C line."""
    full_env = dict(os.environ)
    full_env["PYTHONPATH"] = str(SRC) + os.pathsep + full_env.get("PYTHONPATH", "")
    full_env.pop("L4ACADOS_VERBOSE", None)
    full_env.update(env or {})
    proc = subprocess.run([sys.executable, "-m", "l4acados", *args], cwd=cwd, env=full_env,
                          capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == expect_rc, (
        f"l4acados {' '.join(args)}: exit {proc.returncode}, expected {expect_rc}\n"
        f"--- stdout\n{proc.stdout[-3000:]}\n--- stderr\n{proc.stderr[-3000:]}")
    if "--verbose" not in args and full_env.get("L4ACADOS_VERBOSE") is None:
        lines = C_LINE.findall(proc.stdout)
        assert not lines, f"acados C output on stdout of `l4acados {' '.join(args)}`:\n" \
                          f"{proc.stdout[:2000]}"
    assert "Traceback" not in proc.stderr or "--debug" in args, proc.stderr[-3000:]
    return proc


def table_rows(text: str) -> list[list[str]]:
    """The rows of the markdown tables in ``text`` (header and separator lines dropped)."""
    rows = []
    for line in text.splitlines():
        if line.startswith("|") and not set(line) <= set("|-: "):
            rows.append([c.strip() for c in line.strip().strip("|").split("|")])
    return rows
