"""acados' C output is captured per solver phase and re-emitted through logging.

The mechanism (:mod:`l4acados._output`) is tested on C's own ``printf`` (through ctypes)
in fresh processes whose stdout is a pipe, in both modes (C stdout pointer swap, file
descriptor redirection), verbose or not; then on a real failed QP of acados; and its cost
per phase is measured side by side with an empty loop.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from _cli import C_LINE, SRC

PRINTING = textwrap.dedent('''
    import ctypes, json, logging, os, sys
    records = []
    class H(logging.Handler):
        def emit(self, r):
            records.append((r.name, r.levelname, r.getMessage()))
    logging.getLogger().addHandler(H()); logging.getLogger().setLevel(logging.DEBUG)
    from l4acados._output import capture, log_summary
    libc = ctypes.CDLL(None)
    fd1 = os.readlink("/proc/self/fd/1")
    capture.begin()
    fd1_inside = os.readlink("/proc/self/fd/1")
    libc.printf(b"SQP_RTI: QP solver returned error status 3 QP iteration 35.\\n")
    libc.printf(b"SQP_RTI: QP solver returned error status 3 QP iteration 7.\\n")
    libc.puts(b"some other acados message")
    capture.end()
    libc.printf(b"after the phase\\n"); libc.fflush(None)
    print("python line", flush=True)
    summary = log_summary()
    sys.stderr.write("RESULT " + json.dumps({"mode": capture.mode, "summary": summary,
        "records": records, "fd1_moved": fd1 != fd1_inside}) + "\\n")
''')


def _run(code: str, **env: str) -> tuple[str, dict]:
    full = dict(os.environ)
    full["PYTHONPATH"] = str(SRC) + os.pathsep + full.get("PYTHONPATH", "")
    full.pop("L4ACADOS_VERBOSE", None)
    full.pop("L4ACADOS_CAPTURE", None)
    full.update(env)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env=full, timeout=300)
    assert proc.returncode == 0, proc.stderr
    line = next(ln for ln in proc.stderr.splitlines() if ln.startswith("RESULT "))
    return proc.stdout, json.loads(line[7:])


@pytest.mark.parametrize("mode", ["stdout-swap", "fd"])
def test_c_output_is_captured_counted_and_logged(mode):
    env = {"L4ACADOS_CAPTURE": "fd"} if mode == "fd" else {}
    stdout, res = _run(PRINTING, **env)
    assert res["mode"] == mode
    # inside the phase nothing reached stdout; outside, C and Python print as usual
    assert stdout == "after the phase\npython line\n"
    # the swap never touches descriptor 1, the fallback points it elsewhere
    assert res["fd1_moved"] is (mode == "fd")
    debug = [m for name, level, m in res["records"] if level == "DEBUG"
             and name == "l4acados.acados"]
    assert debug == ["acados: SQP_RTI: QP solver returned error status 3 QP iteration 35.",
                     "acados: SQP_RTI: QP solver returned error status 3 QP iteration 7.",
                     "acados: some other acados message"]
    assert res["summary"].startswith("acados reported 2 failed QPs (status 3: 2) and 1 other "
                                     "line")
    warnings = [m for _, level, m in res["records"] if level == "WARNING"]
    assert warnings == [res["summary"]]


@pytest.mark.parametrize("how", ["environment", "set_verbose"])
def test_verbose_lets_c_output_through(how):
    if how == "environment":
        stdout, res = _run(PRINTING, L4ACADOS_VERBOSE="1")
    else:
        stdout, res = _run("import l4acados; l4acados.set_verbose(verbose=True)\n" + PRINTING)
    assert stdout.splitlines() == [
        "SQP_RTI: QP solver returned error status 3 QP iteration 35.",
        "SQP_RTI: QP solver returned error status 3 QP iteration 7.",
        "some other acados message", "after the phase", "python line"]
    assert res["summary"] is None and not res["fd1_moved"]


FAILING_QP = textwrap.dedent('''
    import json, logging, sys
    import numpy as np
    logging.basicConfig(level=logging.WARNING)
    from l4acados import ResidualLearningMPC
    from l4acados.examples.pendulum.model import CartPoleParameters, cartpole_ocp
    from l4acados.errors import SolverError
    from l4acados._output import capture, log_summary
    mpc = ResidualLearningMPC(cartpole_ocp(CartPoleParameters(), nlp_solver_type="SQP_RTI"))
    statuses = []
    # the pole tip at 3 m violates the hard constraint |tip| <= 2 at stage 0: infeasible QP
    for _ in range(3):
        mpc.solve_for_x0(np.array([3.0, 0, 0, 0]), raise_on_failure=False)
        statuses.append(mpc.get_stats()["status"])
    try:
        mpc.solve_for_x0(np.array([3.0, 0, 0, 0]))
        raised = None
    except SolverError as exc:
        raised = str(exc)
    failures = dict(capture.qp_failures)
    sys.stderr.write("RESULT " + json.dumps({"statuses": statuses, "raised": raised,
        "failures": failures, "summary": log_summary()}) + "\\n")
''')


def test_a_failed_qp_of_acados_is_captured():
    stdout, res = _run(FAILING_QP)
    assert res["statuses"] == [4, 4, 4] and "status 4" in res["raised"]
    assert not C_LINE.search(stdout), stdout
    assert sum(res["failures"].values()) == 4  # one message per failed QP
    assert res["summary"].startswith("acados reported 4 failed QPs (status ")


def test_a_failed_qp_prints_when_verbose():
    stdout, res = _run(FAILING_QP, L4ACADOS_VERBOSE="1")
    assert len(C_LINE.findall(stdout)) >= 4 and res["summary"] is None


def test_capture_cost_per_phase():
    """begin() + end() around a call, side by side with the same loop around nothing."""
    code = textwrap.dedent('''
        import json, sys, time
        from l4acados._output import capture
        def noop():
            return None
        capture.begin(); capture.end()
        b, e, n = capture.begin, capture.end, 20000
        def with_capture():
            for _ in range(n):
                b()
                try:
                    noop()
                finally:
                    e()
        def without():
            for _ in range(n):
                try:
                    noop()
                finally:
                    pass
        best = {}
        for f in (with_capture, without) * 7:
            t = time.perf_counter(); f()
            best[f.__name__] = min(best.get(f.__name__, 1e9), (time.perf_counter() - t) / n)
        sys.stderr.write("RESULT " + json.dumps({"mode": capture.mode, **best}) + "\\n")
    ''')
    _, res = _run(code)
    cost_us = 1e6 * (res["with_capture"] - res["without"])
    print(f"capture per phase ({res['mode']}): {cost_us:.2f} µs")
    assert res["mode"] == "stdout-swap"
    assert cost_us < 2.0  # measured ~0.2-0.3 µs on a loaded 2-core machine


def test_build_output_is_captured(capfd):
    """quiet() (builds, loading) catches C and child-process output at descriptor 1."""
    import ctypes

    from l4acados._acados import quiet
    from l4acados._output import capture

    libc = ctypes.CDLL(None)
    with quiet():
        libc.printf(b"from C inside a build\n")
        os.system("echo from make")  # noqa: S605 (a child process writing to fd 1)
        print("from acados_template")
    libc.fflush(None)
    out = capfd.readouterr().out
    assert "from C" not in out and "from make" not in out and "from acados_template" not in out
    assert capture.poll() == []  # captured() polled (logged) them already
    capture.summary()  # reset the count for the other tests
    np.testing.assert_equal(capture.pending(), 0)


def test_a_forked_worker_has_a_capture_of_its_own():
    """Study workers are forked: parent and child must not read (and empty) one file."""
    code = textwrap.dedent('''
        import ctypes, json, os, sys
        from l4acados._output import capture
        libc = ctypes.CDLL(None)
        capture.begin(); libc.printf(b"parent captured\\n"); capture.end()
        r, w = os.pipe()
        pid = os.fork()
        if pid == 0:
            capture.begin(); libc.printf(b"child captured\\n"); capture.end()
            os.write(w, json.dumps(capture.poll()).encode()); os._exit(0)
        os.waitpid(pid, 0)
        child = json.loads(os.read(r, 1000))
        sys.stderr.write("RESULT " + json.dumps({"child": child, "parent": capture.poll()})
                         + "\\n")
    ''')
    stdout, res = _run(code)
    assert stdout == ""
    assert res == {"child": ["child captured"], "parent": ["parent captured"]}
