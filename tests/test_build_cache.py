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
import pytest

from l4acados.build import build_ocp_solver, problem_key
from l4acados.examples.pendulum.model import CartPoleParameters, cartpole_ocp, cartpole_rk4

SCRIPT = textwrap.dedent("""
    import json, sys, time
    t0 = time.perf_counter()
    from l4acados import ResidualLearningMPC
    from l4acados.examples.pendulum.model import cartpole_ocp
    kw = {} if sys.argv[2] == "default" else {"use_cython": sys.argv[2] == "1"}
    mpc = ResidualLearningMPC(cartpole_ocp(name=sys.argv[1]), **kw)
    ready = time.perf_counter() - t0
    u = mpc.solve_for_x0([0.0, 0.3, 0.0, 0.0])
    print(json.dumps({"cached": mpc.build_info.cached, "dir": str(mpc.build_info.directory),
                      "ready_s": ready, "u": float(u[0])}))
""")


def run_script(cache: Path, name: str, cython: bool | None, cwd: Path) -> subprocess.Popen:
    env = dict(os.environ, L4ACADOS_CACHE_DIR=str(cache))
    flag = "default" if cython is None else "1" if cython else "0"
    return subprocess.Popen([sys.executable, "-c", SCRIPT, name, flag],
                            cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


def result(proc: subprocess.Popen) -> dict:
    out, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err
    return json.loads(out.strip().splitlines()[-1])


def test_cache_reused_across_processes(cache_dir, tmp_path):
    # the default cart-pole controller (other tests build it too: the first run may load it)
    first = result(run_script(cache_dir, "cartpole", None, tmp_path))
    second = result(run_script(cache_dir, "cartpole", None, tmp_path))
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
    s_h, info_h = build_ocp_solver(ocp_h, use_cython=False)  # the interface plays no part
    s_l, info_l = build_ocp_solver(ocp_l, use_cython=False)
    assert info_h.directory != info_l.directory
    assert info_h.model_name != info_l.model_name
    x0 = np.array([0.0, 0.3, 0.0, 0.0])
    for solver, par in ((s_h, heavy), (s_l, light)):  # both loaded in one process
        solver.set(0, "lbx", x0)
        solver.set(0, "ubx", x0)
        assert solver.solve() == 0  # converged: the prediction follows the model exactly
        x1, u0 = solver.get(1, "x"), solver.get(0, "u")
        np.testing.assert_allclose(x1, cartpole_rk4(x0, u0, 0.05, par), atol=1e-7)


def test_key_covers_interface_and_extra_sources(monkeypatch):
    """The key changes with the interface, the acados installation and every extra
    source's name and text (a custom update or the C exchange edited must rebuild, not
    reuse a stale library), and not with the order the sources are given in."""
    ocp = cartpole_ocp(name="keyed", with_nonlinear_constraint=False)

    def key(interface="ctypes", extra=None):
        return problem_key(ocp, kind="ocp", interface=interface, extra=extra)

    base = key(extra={"a.c": "int a;", "b.h": "int b;"})
    assert base == key(extra={"b.h": "int b;", "a.c": "int a;"})
    others = [key("cython", {"a.c": "int a;", "b.h": "int b;"}),
              key(extra={"a.c": "int a; ", "b.h": "int b;"}),
              key(extra={"a2.c": "int a;", "b.h": "int b;"}),
              key(extra={"a.c": "int a;"}), key()]
    # another acados installation (its fingerprint) gives another key too
    import dataclasses

    import l4acados.build as build

    real = build.acados
    monkeypatch.setattr(build, "acados",
                        lambda: dataclasses.replace(real(), fingerprint="another acados"))
    others.append(key(extra={"a.c": "int a;", "b.h": "int b;"}))
    assert len({base, *others}) == 1 + len(others)


DAMAGE = textwrap.dedent("""
    import json, sys, warnings
    import numpy as np
    from l4acados.build import build_ocp_solver
    from l4acados.examples.pendulum.model import cartpole_ocp
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        solver, info = build_ocp_solver(cartpole_ocp(name="damaged", N=5), use_cython=False)
    solver.set(0, "lbx", np.array([0.0, 0.3, 0.0, 0.0]))
    solver.set(0, "ubx", np.array([0.0, 0.3, 0.0, 0.0]))
    print(json.dumps({"cached": info.cached, "dir": str(info.directory),
                      "status": solver.solve(), "warnings": [str(x.message) for x in w]}))
""")


@pytest.mark.parametrize("damage", ["library size", "key"])
def test_damaged_cache_entry_is_rebuilt(tmp_path, damage):
    """A cache entry whose marker does not match (a library of another size than built, as
    a truncated copy would be; another key) is not loaded: it is rebuilt, with a warning
    that says why. (Each build in its own process: a library loaded here must not be
    rebuilt under it.)"""
    def run():
        env = dict(os.environ, L4ACADOS_CACHE_DIR=str(tmp_path / "cache"))
        out = subprocess.run([sys.executable, "-c", DAMAGE], cwd=tmp_path, env=env,
                             capture_output=True, text=True, timeout=600)
        assert out.returncode == 0, out.stderr
        return json.loads(out.stdout.strip().splitlines()[-1])

    first = run()
    assert not first["cached"] and first["status"] == 0
    marker = Path(first["dir"]) / "l4acados_build.json"
    meta = json.loads(marker.read_text())
    if damage == "key":
        meta["key"] = "0" * 64
    else:
        lib = next(iter(meta["libraries"]))
        meta["libraries"][lib] += 1
    marker.write_text(json.dumps(meta))
    second = run()
    assert second["dir"] == first["dir"] and not second["cached"] and second["status"] == 0
    assert any("removing and rebuilding" in m for m in second["warnings"]), second["warnings"]
    assert run()["cached"]  # the rebuilt entry is used again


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


# ------------------------------------------------ solver interfaces (use_cython) and exchange
def _zero_model():
    from l4acados.models import CallableResidualModel

    return CallableResidualModel(lambda z: np.zeros((z.shape[0], 4)),
                                 lambda z: np.zeros((z.shape[0], 4, 5)))


def _controller(use_cython, linearization="embedded", ocp=None):
    """The zero-residual cart-pole controller of ``test_equivalence`` (same builds)."""
    from l4acados import ResidualLearningMPC

    ocp = cartpole_ocp(CartPoleParameters()) if ocp is None else ocp
    kw = {} if use_cython == "default" else {"use_cython": use_cython}
    return ResidualLearningMPC(ocp, residual_model=_zero_model(), linearization=linearization,
                               **kw)


def _interface(info) -> str:
    return info.directory.name.rsplit("_", 1)[1]


def test_default_interfaces():
    """``use_cython=None`` (the default): ctypes OCP solver (no Cython wrapper compiled),
    Cython integrators for external mode; ``True`` / ``False`` apply to every solver."""
    default = _controller("default", "external")
    assert _interface(default.build_info) == "ctypes"
    assert hasattr(default.solver, "shared_lib")  # acados' ctypes AcadosOcpSolver
    assert [_interface(i) for i in default.build_infos[1:]] == ["cython"]
    for flag, name in ((True, "cython"), (False, "ctypes")):
        mpc = _controller(flag, "external")
        assert {_interface(i) for i in mpc.build_infos} == {name}
        assert hasattr(mpc.solver, "shared_lib") == (not flag)
    assert build_ocp_solver.__kwdefaults__["use_cython"] is True  # direct users: unchanged


def test_exchange_call_equals_custom_update():
    """The direct ctypes call of the custom update writes what acados' own
    ``custom_update`` method (ctypes) and the Cython one write, with the same status."""
    from l4acados._exchange import CMD_GET_U0, CMD_READ_ITERATE
    from l4acados.controllers.backends import exchange_call

    mpcs = [_controller(True), _controller(False)]
    x0 = np.array([0.0, 0.4, 0.1, -0.2])
    for mpc in mpcs:
        for _ in range(3):
            mpc.solve_for_x0(x0)
    s_cy, s_ct = mpcs[0].solver, mpcs[1].solver
    L = 2 + 20 * 5 + 4
    for cmd in (CMD_READ_ITERATE, CMD_GET_U0, 99.0):  # 99: unknown command, status -3
        bufs = [np.full(L, 7.0) for _ in range(4)]
        for b in bufs:
            b[0] = cmd
        st = [exchange_call(s_ct, bufs[0])(), type(s_ct).custom_update(s_ct, bufs[1]),
              s_cy.custom_update(bufs[2]), exchange_call(s_cy, bufs[3])()]
        assert len(set(st)) == 1, st
        for b in bufs[1:]:
            np.testing.assert_array_equal(b, bufs[0])
    # the replaced method of the ctypes solver (the zoGPMPC hook calls it) as acados' own
    a, b = np.zeros(L), np.zeros(L)
    a[0] = b[0] = CMD_READ_ITERATE
    assert s_ct.custom_update(a) == type(s_ct).custom_update(s_ct, b) == 0
    np.testing.assert_array_equal(a, b)
    assert a[2:].any()
    with pytest.raises(ValueError, match="1-D C-contiguous"):
        exchange_call(s_ct, np.zeros((2, L))[:, 0])


def test_native_caller_and_its_ctypes_fallback(monkeypatch, tmp_path):
    """The compiled caller is what a ctypes solver's exchange uses; without it (no compiler,
    ``L4ACADOS_NATIVE_CALL=0``) the ctypes call, with the same results."""
    from l4acados import _native_call
    from l4acados._exchange import CMD_READ_ITERATE
    from l4acados.controllers.backends import exchange_call

    mpc = _controller(False)
    mpc.solve_for_x0(np.array([0.0, 0.4, 0.1, -0.2]))
    caller = _native_call.caller_type()
    assert caller is not None  # CI has a compiler and Python's headers
    a, b = np.zeros(106), np.zeros(106)
    a[0] = b[0] = CMD_READ_ITERATE
    call = exchange_call(mpc.solver, a)
    assert isinstance(call, caller)
    with pytest.raises(TypeError, match="no arguments"):
        call(a)
    monkeypatch.setenv("L4ACADOS_NATIVE_CALL", "0")
    fallback = exchange_call(mpc.solver, b)
    assert not isinstance(fallback, caller)
    assert call() == fallback() == 0
    np.testing.assert_array_equal(a, b)
    assert a[2:].any()
    # a compiler that fails: logged, None, no exception
    monkeypatch.delenv("L4ACADOS_NATIVE_CALL")
    monkeypatch.setattr(_native_call, "_state", {})
    monkeypatch.setenv("L4ACADOS_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("CC", "false")
    assert _native_call.caller_type() is None
    assert not list((tmp_path / "native").rglob("*.so"))


def test_cython_and_ctypes_controllers_agree():
    """Closed loop, both interfaces: every step's ``u0`` (x0 written and u0 read through the
    exchange) and plan agree to 1e-10 with the Cython controller, where acados' own
    ``set``/``get`` are used for the comparison."""
    from l4acados.examples.pendulum.model import cartpole_rk4

    cy, ct = _controller(True), _controller(False)
    x = np.array([0.0, np.pi / 6, 0.0, 0.0])
    for _ in range(6):
        u_ct = ct.solve_for_x0(x)
        cy.solver.set(0, "lbx", x)
        cy.solver.set(0, "ubx", x)
        cy.solve()
        u_cy = cy.solver.get(0, "u")
        np.testing.assert_allclose(u_ct, u_cy, atol=1e-10, rtol=0)
        for k in range(21):
            np.testing.assert_allclose(ct.solver.get(k, "x"), cy.solver.get(k, "x"),
                                       atol=1e-10, rtol=0)
        X, U = ct.get_solution()  # through the exchange: what acados' get reads
        np.testing.assert_array_equal(X, [ct.solver.get(k, "x") for k in range(21)])
        np.testing.assert_array_equal(U, [ct.solver.get(k, "u") for k in range(20)])
        for side in ("lbx", "ubx"):  # both sides of x0 in the QP (a lone lbx may suffice)
            np.testing.assert_allclose(ct.solver.get_from_qp_in(0, side),
                                       cy.solver.get_from_qp_in(0, side), atol=1e-10, rtol=0)
        x = cartpole_rk4(x, u_cy, 0.05, CartPoleParameters())
    assert abs(x[1]) < np.pi / 6  # the loop did something


def test_solve_for_x0_refuses_a_partially_bounded_stage_0():
    """Stage 0 bounding only some states (``nbx_0 != nx``): ``solve_for_x0`` refuses with
    a clear error before acados (whose ``set`` would raise its dimension error)."""
    from l4acados.errors import UnsupportedOcpError

    ocp = cartpole_ocp(CartPoleParameters(), name="cp_partial_x0")
    c = ocp.constraints
    if hasattr(type(c), "has_x0"):  # acados >= 0.4: drop x0 (nbx_0 = nx) first
        c.x0 = None
    c.idxbx_0 = np.array([0, 1])
    c.lbx_0 = c.ubx_0 = np.zeros(2)
    if hasattr(c, "idxbxe_0"):
        c.idxbxe_0 = np.array([0, 1])
    mpc = _controller(False, ocp=ocp)
    with pytest.raises(UnsupportedOcpError, match=r"bounds the states \[0, 1\].*not all 4"):
        mpc.solve_for_x0(np.zeros(4))


def test_list_backend_clones_print_nothing(capfd):
    """Every ctypes solver instance is loaded quietly (acados' constructor prints)."""
    from l4acados import BatchResidualLearningMPC

    mpc = BatchResidualLearningMPC(cartpole_ocp(CartPoleParameters()), 3,
                                   residual_model=_zero_model(), backend="list")
    capfd.readouterr()
    mpc2 = BatchResidualLearningMPC(cartpole_ocp(CartPoleParameters()), 3,
                                    residual_model=_zero_model(), backend="list")
    assert len(mpc2.solvers) == 3 and mpc2.build_info.directory == mpc.build_info.directory
    assert capfd.readouterr().out == ""
    U0 = mpc2.solve_for_x0(np.tile([0.0, 0.3, 0.0, 0.0], (3, 1)))
    np.testing.assert_array_equal(U0, [s.get(0, "u") for s in mpc2.solvers])


def test_default_hot_path_makes_no_python_solver_call(monkeypatch):
    """With the default (ctypes) OCP solver, ``solve_for_x0`` and ``get_solution`` reach
    the solver only through the C exchange: no acados Python method is called."""
    mpc = _controller("default")
    mpc.solve_for_x0(np.array([0.0, 0.3, 0.0, 0.0]))

    def forbidden(*args, **kwargs):
        raise AssertionError("an acados Python call in the hot path")

    for method in ("set", "get", "solve", "options_set", "constraints_set", "custom_update",
                   "get_stats", "cost_set"):
        monkeypatch.setattr(mpc.solver, method, forbidden)
    for x in (0.2, 0.1, 0.0):
        u = mpc.solve_for_x0(np.array([0.0, x, 0.0, 0.0]))
        X, U = mpc.get_solution()
        np.testing.assert_array_equal(u, U[0])
        np.testing.assert_array_equal(X[0], [0.0, x, 0.0, 0.0])


def test_fast_setters_equal_acados_own_methods():
    """A ctypes solver's ``constraints_set`` / ``cost_set`` / ``set`` (replaced on the
    instance, :func:`l4acados._compat.install_fast_setters`) write what acados' own methods
    write: two controllers of one build, one set through the instance, the other through
    acados' class methods, give the same QPs and iterates bit for bit; what the fast path
    does not take (a wrong size, a matrix, a scalar) keeps acados' behaviour."""
    from l4acados.examples.pendulum.model import cartpole_rk4

    fast, ref = _controller(False), _controller(False)
    assert fast.solver.constraints_set.__name__ == "constraints_set"
    assert not hasattr(fast.solver.constraints_set, "__func__")  # not acados' bound method
    cls = type(ref.solver)
    rng = np.random.default_rng(5)
    x = np.array([0.0, np.pi / 6, 0.0, 0.0])
    for _ in range(4):
        f = rng.uniform(20.0, 40.0, 21)
        yref = rng.normal(0.0, 0.2, (21, 5))
        for mpc, own in ((fast, False), (ref, True)):
            s = mpc.solver
            cset = (lambda *a, s=s: cls.constraints_set(s, *a)) if own else s.constraints_set
            kset = (lambda *a, s=s: cls.cost_set(s, *a)) if own else s.cost_set
            sset = (lambda *a, s=s: cls.set(s, *a)) if own else s.set
            sset(0, "lbx", x)
            sset(0, "ubx", x)
            for k in range(20):
                (cset if k % 2 else sset)(k, "lbu", np.array([-f[k]]))
                cset(k, "ubu", np.array([f[k]]))
                (kset if k % 2 else sset)(k, "yref", yref[k])
            kset(20, "yref", yref[20, :4].copy())
            mpc.solve()
        for k in range(20):
            for side in ("lbu", "ubu"):
                np.testing.assert_array_equal(fast.solver.get_from_qp_in(k, side),
                                              ref.solver.get_from_qp_in(k, side))
        for side in ("lbx", "ubx"):
            np.testing.assert_array_equal(fast.solver.get_from_qp_in(0, side),
                                          ref.solver.get_from_qp_in(0, side))
        Xf, Uf = fast.get_solution()
        Xr, Ur = ref.get_solution()
        np.testing.assert_array_equal(Xf, Xr)
        np.testing.assert_array_equal(Uf, Ur)
        x = cartpole_rk4(x, Uf[0], 0.05, CartPoleParameters())
    # not the plain case: acados' own method, its errors
    with pytest.raises(Exception, match="mismatching dimension"):
        fast.solver.constraints_set(3, "lbu", np.zeros(2))
    with pytest.raises(Exception, match="mismatching dimension"):
        fast.solver.cost_set(3, "yref", np.zeros(4))
    fast.solver.constraints_set(3, "lbu", -30.0)  # a scalar: converted by acados
    np.testing.assert_array_equal(fast.solver.get(0, "x"), ref.solver.get(0, "x"))
