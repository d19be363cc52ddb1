"""The build cache: reused across processes, keyed by the problem (no collisions between
different problems with the same model name), safe when two processes build at once, and
never writing into the working directory."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np

from l4acados.build import build_ocp_solver, problem_key
from l4acados.examples.pendulum.model import CartPoleParameters, cartpole_ocp, cartpole_rk4

SCRIPT = textwrap.dedent("""
    import json, sys, time
    t0 = time.perf_counter()
    from l4acados import ResidualLearningMPC
    from l4acados.examples.pendulum.model import cartpole_ocp
    mpc = ResidualLearningMPC(cartpole_ocp(name=sys.argv[1]), use_cython=sys.argv[2] == "1")
    ready = time.perf_counter() - t0
    u = mpc.solve_for_x0([0.0, 0.3, 0.0, 0.0])
    print(json.dumps({"cached": mpc.build_info.cached, "dir": str(mpc.build_info.directory),
                      "ready_s": ready, "u": float(u[0])}))
""")


def run_script(cache: Path, name: str, cython: bool, cwd: Path) -> subprocess.Popen:
    env = dict(os.environ, L4ACADOS_CACHE_DIR=str(cache))
    return subprocess.Popen([sys.executable, "-c", SCRIPT, name, "1" if cython else "0"],
                            cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


def result(proc: subprocess.Popen) -> dict:
    out, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err
    return json.loads(out.strip().splitlines()[-1])


def test_cache_reused_across_processes(cache_dir, tmp_path):
    # the default cart-pole controller (other tests build it too: the first run may load it)
    first = result(run_script(cache_dir, "cartpole", True, tmp_path))
    second = result(run_script(cache_dir, "cartpole", True, tmp_path))
    assert second["cached"]
    assert second["dir"] == first["dir"]
    assert second["u"] == first["u"]
    assert Path(second["dir"]).is_relative_to(cache_dir)
    assert list(tmp_path.iterdir()) == []  # nothing in the cwd


def test_concurrent_builds_of_the_same_problem(tmp_path):
    cache = tmp_path / "fresh-cache"
    work = tmp_path / "work"
    work.mkdir()
    procs = [run_script(cache, "cp_race", False, work) for _ in range(2)]
    results = [result(p) for p in procs]
    assert results[0]["dir"] == results[1]["dir"]
    assert sorted(r["cached"] for r in results) == [False, True]  # built once, reused once
    assert results[0]["u"] == results[1]["u"]
    assert list(work.iterdir()) == []


def test_same_model_name_different_problems_do_not_collide():
    heavy = CartPoleParameters(pole_mass=0.5)
    light = CartPoleParameters(pole_mass=0.05)
    kw = dict(name="same_name", with_nonlinear_constraint=False, nlp_solver_type="SQP")
    ocp_h = cartpole_ocp(heavy, **kw)
    ocp_l = cartpole_ocp(light, **kw)
    assert problem_key(ocp_h, kind="ocp", interface="cython") != problem_key(
        ocp_l, kind="ocp", interface="cython")
    s_h, info_h = build_ocp_solver(ocp_h)
    s_l, info_l = build_ocp_solver(ocp_l)
    assert info_h.directory != info_l.directory
    assert info_h.model_name != info_l.model_name
    x0 = np.array([0.0, 0.3, 0.0, 0.0])
    for solver, par in ((s_h, heavy), (s_l, light)):  # both loaded in one process
        solver.set(0, "lbx", x0)
        solver.set(0, "ubx", x0)
        assert solver.solve() == 0  # converged: the prediction follows the model exactly
        x1, u0 = solver.get(1, "x"), solver.get(0, "u")
        np.testing.assert_allclose(x1, cartpole_rk4(x0, u0, 0.05, par), atol=1e-7)


def test_user_ocp_is_not_modified():
    ocp = cartpole_ocp(name="untouched")
    before = (ocp.model.name, ocp.code_export_directory, ocp.solver_options.integrator_type)
    build_ocp_solver(ocp)
    from l4acados import ResidualLearningMPC

    ResidualLearningMPC(ocp, linearization="external")
    after = (ocp.model.name, ocp.code_export_directory, ocp.solver_options.integrator_type)
    assert after == before


def test_casadi_is_the_real_wheel():
    import casadi

    major, minor = (int(v) for v in casadi.__version__.split(".")[:2])
    assert (major, minor) >= (3, 6)
    x = casadi.SX.sym("x", 2)
    f = casadi.Function("f", [x], [casadi.jacobian(casadi.sin(x[0]) * x[1], x)])
    np.testing.assert_allclose(np.asarray(f([0.0, 2.0])).ravel(), [2.0, 0.0])
    # the slimmed copy from comma-deps-acados lacks the plugins of the real wheel
    plugins = list(Path(casadi.__file__).parent.glob("libcasadi_*"))
    assert plugins, "casadi plugins missing: the slimmed casadi of comma-deps-acados won"
    opti_solver = casadi.nlpsol("s", "ipopt", {"x": x, "f": casadi.sumsqr(x - 1)},
                                {"ipopt.print_level": 0, "print_time": False})
    np.testing.assert_allclose(np.asarray(opti_solver(x0=[0, 0])["x"]).ravel(), [1, 1],
                               atol=1e-6)


def test_import_does_no_work():
    code = ("import sys, l4acados, l4acados.models; "
            "print(any(m.startswith(('acados_template', 'torch', 'jax')) for m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
