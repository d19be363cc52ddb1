"""``l4acados.capture_acados_output()``: acados' C output of a plain ``AcadosOcpSolver``
captured in a ``with`` block, nothing printed, printing restored after it.

The solver is the plain cart-pole OCP that ``test_build_cache`` builds (same problem, same
cache entry: no extra build). A pole tip at 3 m violates the hard tip constraint
``|tip| <= 2`` at stage 0, so the QP is infeasible and libacados prints one line in C.
"""

from __future__ import annotations

import ctypes
import json
import logging
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

import l4acados
from _cli import SRC
from l4acados.build import build_ocp_solver
from l4acados.examples.pendulum.model import cartpole_ocp

QP_FAILURE = "QP solver returned error status"


@pytest.fixture(scope="module")
def infeasible_solver():
    solver, _ = build_ocp_solver(cartpole_ocp(name="untouched"))
    x0 = np.array([3.0, 0.0, 0.0, 0.0])
    solver.set(0, "lbx", x0)
    solver.set(0, "ubx", x0)
    return solver


def test_plain_solver_output_is_captured_and_nothing_printed(infeasible_solver, capfd,
                                                              caplog):
    libc = ctypes.CDLL(None)
    capfd.readouterr()
    with caplog.at_level(logging.DEBUG, logger="l4acados.acados"), \
            l4acados.capture_acados_output() as out:
        status = infeasible_solver.solve()
        print("a python line")
        assert out.text == ""  # filled when the block ends
    assert status == 4  # QP failure
    printed = capfd.readouterr()
    assert printed.out == "" and printed.err == ""
    assert sum(QP_FAILURE in ln for ln in out.lines) == 1, out.text
    assert out.lines[-1] == "a python line"
    assert any(QP_FAILURE in r.getMessage() for r in caplog.records)
    # after the block C's stdout reaches descriptor 1 again
    libc.printf(b"after the block\n")
    libc.fflush(None)
    assert capfd.readouterr().out == "after the block\n"


def test_captures_when_verbose_and_nests(infeasible_solver, capfd):
    l4acados.set_verbose(True)
    try:
        capfd.readouterr()
        with l4acados.capture_acados_output() as outer:
            with l4acados.capture_acados_output() as inner:
                infeasible_solver.solve()
            infeasible_solver.solve()
    finally:
        l4acados.set_verbose(False)
    assert capfd.readouterr().out == ""
    assert sum(QP_FAILURE in ln for ln in inner.lines) == 1, inner.text
    assert sum(QP_FAILURE in ln for ln in outer.lines) == 1, outer.text


BUFFERED = textwrap.dedent('''
    import ctypes, json, sys
    import numpy as np
    import l4acados
    from l4acados.build import build_ocp_solver
    from l4acados.examples.pendulum.model import cartpole_ocp
    solver, _ = build_ocp_solver(cartpole_ocp(name="untouched"))
    x0 = np.array([3.0, 0.0, 0.0, 0.0])
    solver.set(0, "lbx", x0)
    solver.set(0, "ubx", x0)
    libc = ctypes.CDLL(None)
    libc.printf(b"before the block\\n")
    with l4acados.capture_acados_output() as out:
        status = solver.solve()
        libc.printf(b"inside the block\\n")
    libc.printf(b"after the block\\n")
    sys.stderr.write("RESULT " + json.dumps({"status": status, "lines": out.lines}) + "\\n")
''')


def test_c_buffered_output_goes_where_it_was_printed(tmp_path):
    """A process whose stdout is a pipe (C's stdout fully buffered: PYTHONUNBUFFERED
    removed, it would unbuffer it): what C buffered before the block is printed, not
    captured; what it buffered inside is captured, not printed."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"}
    env["PYTHONPATH"] = str(SRC) + os.pathsep + env.get("PYTHONPATH", "")
    proc = subprocess.run([sys.executable, "-c", BUFFERED], capture_output=True, text=True,
                          env=env, cwd=tmp_path, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    res = json.loads(proc.stderr.rsplit("RESULT ", 1)[1])
    assert res["status"] == 4
    assert proc.stdout == "before the block\nafter the block\n"
    assert sum(QP_FAILURE in ln for ln in res["lines"]) == 1, res
    assert res["lines"][-1] == "inside the block"


NO_STDOUT = textwrap.dedent('''
    import ctypes, json, os, sys
    import l4acados
    sys.stdout.flush()
    os.close(1)  # a process without descriptor 1 (a daemon, a closed pipe)
    libc = ctypes.CDLL(None)
    with l4acados.capture_acados_output() as out:
        libc.printf(b"inside the block\\n")
    sys.stderr.write("RESULT " + json.dumps({"lines": out.lines,
                                             "fd1": os.path.exists("/proc/self/fd/1")}))
''')


def test_without_descriptor_1(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"}
    env["PYTHONPATH"] = str(SRC) + os.pathsep + env.get("PYTHONPATH", "")
    proc = subprocess.run([sys.executable, "-c", NO_STDOUT], capture_output=True, text=True,
                          env=env, cwd=tmp_path, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    res = json.loads(proc.stderr.rsplit("RESULT ", 1)[1])
    assert res == {"lines": ["inside the block"], "fd1": False}
