"""BatchResidualLearningMPC: n instances, one model call, same iterates as n controllers.

Each instance gets its own initial state and cost reference; in a closed loop of several
steps, every instance's X, U (and for SQP its KKT residual history and iteration count)
equal those of an independent ResidualLearningMPC on the same data to 1e-10, for SQP and
SQP-RTI and both linearizations. A failing instance (QP failure, NaN from its own residual)
is reported and the others are untouched; bad input gets clear errors.
"""

from __future__ import annotations

import numpy as np
import pytest

from _analytic_residual import B_RES, g_jac, g_numpy
from l4acados import BatchResidualLearningMPC, ResidualLearningMPC, _compat
from l4acados.errors import BatchSolverError, NonFiniteError, ShapeError
from l4acados.examples.pendulum.model import CartPoleParameters, cartpole_ocp, cartpole_rk4
from l4acados.models import CallableResidualModel

#: the list of solvers runs on every acados; acados' batch solver where it exists
BACKENDS = ["list"] + (["batch"] if _compat.has_batch_solver() else [])
PAR = CartPoleParameters()
DT = 1.0 / 20
TOL = 1e-10
N_BATCH = 3




class Recording(CallableResidualModel):
    """The analytic residual, recording the shape of every call."""

    def __init__(self, nan_if_p_above: float | None = None):
        self.calls: list[tuple[int, ...]] = []
        self.nan_if_p_above = nan_if_p_above

        def fun(z):
            self.calls.append(z.shape)
            out = g_numpy(z)
            if self.nan_if_p_above is not None:
                out[z[:, 0] > self.nan_if_p_above] = np.nan
            return out

        super().__init__(fun, g_jac, input_dim=5, output_dim=2)


def ocp_for(typ):
    ocp = cartpole_ocp(PAR, nlp_solver_type=typ)
    ocp.solver_options.nlp_solver_max_iter = 300
    return ocp


X0 = np.array([[0.0, np.pi / 6, 0.0, 0.0], [0.1, -0.3, 0.2, 0.0], [-0.2, 0.2, 0.0, 0.5]])
YREF = np.array([[0.0, 0, 0, 0, 0], [0.3, 0, 0, 0, 0], [-0.3, 0, 0, 0, 0]])


def true_step(x, u):
    z = np.concatenate([x, u])[None]
    return cartpole_rk4(x, u, DT, PAR) + B_RES @ g_numpy(z)[0]


@pytest.fixture(scope="module", params=[(t, m, b) for t in ("SQP_RTI", "SQP")
                                        for m in ("embedded", "external") for b in BACKENDS],
                ids=lambda p: "-".join(p))
def setup(request):
    typ, mode, backend = request.param
    model = Recording()
    batch = BatchResidualLearningMPC(ocp_for(typ), N_BATCH, B_RES, model, linearization=mode,
                                     backend=backend)
    assert batch.backend == backend
    refs = [ResidualLearningMPC(ocp_for(typ), B_RES, Recording(), linearization=mode)
            for _ in range(N_BATCH)]
    return typ, batch, refs, model


def set_references(batch, refs):
    for i in range(N_BATCH):
        for k in range(batch.N):
            batch.set(i, k, "yref", YREF[i])
            refs[i].cost_set(k, "yref", YREF[i])


def test_closed_loop_equals_independent_controllers(setup):
    typ, batch, refs, model = setup
    for i in range(N_BATCH):
        batch.reset(i)
        refs[i].solver.reset()
    set_references(batch, refs)
    X0s = X0.copy()
    for _ in range(6):
        model.calls.clear()
        U0 = batch.solve_for_x0(X0s)
        assert U0.shape == (N_BATCH, 1)
        X, U = batch.get_solution()
        assert X.shape == (N_BATCH, batch.N + 1, 4) and U.shape == (N_BATCH, batch.N, 1)
        stats = batch.get_stats()
        for i in range(N_BATCH):
            u_ref = refs[i].solve_for_x0(X0s[i])
            Xr, Ur = refs[i].get_solution()
            np.testing.assert_allclose(X[i], Xr, atol=TOL, rtol=0)
            np.testing.assert_allclose(U[i], Ur, atol=TOL, rtol=0)
            np.testing.assert_allclose(U0[i], u_ref, atol=TOL, rtol=0)
            if typ == "SQP":
                rs = refs[i].get_stats()
                assert stats["sqp_iter_per_instance"][i] == rs["sqp_iter"]
                hist = np.array([r[i] for r in stats["residuals"]])
                hist = hist[np.all(np.isfinite(hist), axis=1)]
                np.testing.assert_allclose(hist, rs["residuals"], atol=TOL, rtol=1e-8)
        np.testing.assert_array_equal(batch.status, 0)
        # one model call per batched iteration, on all instances' stages at once
        assert model.calls and model.calls[0] == (N_BATCH * batch.N, 5)
        if typ == "SQP_RTI":
            assert len(model.calls) == 1
        else:
            assert len(model.calls) == stats["sqp_iter"] + 1
        X0s = np.array([true_step(X0s[i], U0[i]) for i in range(N_BATCH)])


@pytest.mark.parametrize("mode", ["embedded", "external"])
@pytest.mark.parametrize("backend", BACKENDS)
def test_rti_preparation_feedback_split(mode, backend):
    batch = BatchResidualLearningMPC(ocp_for("SQP_RTI"), N_BATCH, B_RES, Recording(),
                                     linearization=mode, backend=backend)
    refs = [ResidualLearningMPC(ocp_for("SQP_RTI"), B_RES, Recording(), linearization=mode)
            for _ in range(N_BATCH)]
    for i in range(N_BATCH):
        batch.reset(i)
        refs[i].solver.reset()
    set_references(batch, refs)
    for _ in range(3):
        batch.preparation()
        for i in range(N_BATCH):
            refs[i].preparation()
            batch.set(i, 0, "lbx", X0[i])
            batch.set(i, 0, "ubx", X0[i])
            refs[i].set(0, "lbx", X0[i])
            refs[i].set(0, "ubx", X0[i])
        res = batch.feedback()
        assert res.success and res.failed.size == 0
        X, U = batch.get_solution()
        for i in range(N_BATCH):
            refs[i].feedback()
            Xr, Ur = refs[i].get_solution()
            np.testing.assert_allclose(X[i], Xr, atol=TOL, rtol=0)
            np.testing.assert_allclose(U[i], Ur, atol=TOL, rtol=0)


@pytest.fixture(scope="module", params=BACKENDS)
def rti_embedded(request):
    return BatchResidualLearningMPC(ocp_for("SQP_RTI"), N_BATCH, B_RES, Recording(),
                                    backend=request.param)


def _reference():
    return ResidualLearningMPC(ocp_for("SQP_RTI"), B_RES, CallableResidualModel(
        g_numpy, g_jac, input_dim=5, output_dim=2))


def test_nan_from_one_instance_is_isolated(rti_embedded):
    batch, model, ref = rti_embedded, rti_embedded.residual_model, _reference()
    batch.reset()
    ref.solver.reset()
    X0s = X0.copy()
    # instance 1's initial guess has the cart far out, where its residual returns NaN
    Xg, Ug = np.zeros((N_BATCH, batch.N + 1, 4)), np.zeros((N_BATCH, batch.N, 1))
    Xg[1, :, 0] = 3.0
    batch.set_iterate(Xg, Ug)
    model.nan_if_p_above = 2.5
    try:
        with pytest.raises(BatchSolverError) as err:
            batch.solve_for_x0(X0s)
        assert err.value.failed == [1]
        assert "instance 1" in str(err.value)
        res = err.value.result
        assert res.status[1] == 1 and res.status[0] == 0 and res.status[2] == 0
        for _ in range(2):  # the others go on exactly as if instance 1 did not exist
            out = batch.solve_for_x0(X0s, raise_on_failure=False)
            assert list(batch.last_result.failed) == [1]
        for _ in range(3):
            ref.solve_for_x0(X0s[2])
        X, _ = batch.get_solution()
        Xr, _ = ref.get_solution()
        np.testing.assert_allclose(X[2], Xr, atol=TOL, rtol=0)
        assert np.all(np.isfinite(out[[0, 2]]))
    finally:
        model.nan_if_p_above = None


def test_qp_failure_of_one_instance_is_isolated(rti_embedded):
    batch, ref = rti_embedded, _reference()
    batch.reset()
    ref.solver.reset()
    # instance 0: contradictory input bounds at stage 3 make its QP infeasible
    batch.constraints_set(0, 3, "lbu", np.array([10.0]))
    batch.constraints_set(0, 3, "ubu", np.array([-10.0]))
    try:
        for _ in range(3):
            batch.solve_for_x0(X0, raise_on_failure=False)
            assert list(batch.last_result.failed) == [0]
            assert batch.status[0] == 4  # QP_FAILURE
            ref.solve_for_x0(X0[1])
        X, U = batch.get_solution()
        Xr, Ur = ref.get_solution()
        np.testing.assert_allclose(X[1], Xr, atol=TOL, rtol=0)
        np.testing.assert_allclose(U[1], Ur, atol=TOL, rtol=0)
    finally:
        batch.constraints_set(0, 3, "lbu", np.array([-40.0]))
        batch.constraints_set(0, 3, "ubu", np.array([40.0]))


def test_bad_input_gets_clear_errors(rti_embedded):
    batch = rti_embedded
    with pytest.raises(ValueError, match="n_batch"):
        BatchResidualLearningMPC(ocp_for("SQP_RTI"), 0, B_RES, Recording())
    with pytest.raises(TypeError, match="n_batch"):
        BatchResidualLearningMPC(ocp_for("SQP_RTI"), 2.0, B_RES, Recording())
    with pytest.raises(ShapeError, match=r"X0: expected shape \(n_batch, 4\) = \(3, 4\)"):
        batch.solve_for_x0(np.zeros((2, 4)))
    with pytest.raises(ShapeError, match="X0"):
        batch.solve_for_x0(np.zeros((3, 5)))
    with pytest.raises(NonFiniteError, match=r"rows \[2\]"):
        bad = X0.copy()
        bad[2, 1] = np.nan
        batch.solve_for_x0(bad)
    with pytest.raises(IndexError, match="0 <= i < n_batch = 3, got 3"):
        batch.set(3, 0, "x", np.zeros(4))
    with pytest.raises(IndexError, match="n_batch"):
        batch.get(-1, 0, "x")
    with pytest.raises(IndexError, match=r"stage: expected an int in \[0, N\]"):
        batch.set(0, 21, "x", np.zeros(4))
    with pytest.raises(ShapeError, match=r"yref at stage 0: expected shape \(n_batch, 5\)"):
        batch.set_all(0, "yref", np.zeros((2, 5)))
    with pytest.raises(ShapeError, match=r"x at stage 2: expected shape \(n_batch, 4\) = "
                                         r"\(3, 4\), got \(3, 5\)"):
        batch.set_all(2, "x", np.zeros((3, 5)))
    with pytest.raises(ShapeError, match=r"p at stage 0: expected shape \(n_batch, 0\)"):
        batch.set_all(0, "p", np.zeros((3, 1)))
    with pytest.raises(ShapeError, match="P: expected shape"):
        batch.set_params(np.zeros((3, 21, 1)))
    with pytest.raises(ShapeError, match="X, U"):
        batch.set_iterate(np.zeros((3, 21, 4)), np.zeros((3, 21, 1)))
    with pytest.raises(NonFiniteError, match=r"U: expected finite values, got non-finite at index "
                                             r"\[\[1, 4, 0\]\]"):
        U_nan = np.zeros((3, 20, 1))
        U_nan[1, 4, 0] = np.nan
        batch.set_iterate(np.zeros((3, 21, 4)), U_nan)
    with pytest.raises(NonFiniteError, match="lbu at stage 2: expected no NaN"):
        batch.constraints_set(0, 2, "lbu", [np.nan])
    with pytest.raises(ValueError, match="rti_phase"):
        batch.options_set("rti_phase", 1)


def test_set_all_checks_widths_before_acados(rti_embedded):
    """acados' batched setters end the process on a wrong width: every field set_all hands
    them is checked against acados' dimensions first (lbu: one input bound; u: none at N)."""
    batch = rti_embedded
    with pytest.raises(ShapeError, match=r"lbu at stage 3: expected shape \(n_batch, 1\) = "
                                         r"\(3, 1\), got \(3, 2\)"):
        batch.set_all(3, "lbu", np.zeros((3, 2)))
    with pytest.raises(ShapeError, match=r"u at stage 20: expected shape \(n_batch, 0\)"):
        batch.set_all(batch.N, "u", np.zeros((3, 1)))
    batch.set_all(3, "lbu", np.full((3, 1), -40.0))  # the right width goes through
    W = ocp_for("SQP_RTI").cost.W
    batch.set_all(3, "W", np.array([W * (1 + i) for i in range(3)]))  # (instance by instance)
    with pytest.raises(ShapeError, match=r"W at stage 3: expected shape \(n_batch, rows, "
                                         r"cols\) with n_batch = 3, got \(2, 5, 5\)"):
        batch.set_all(3, "W", np.array([W, W]))
    batch.set_all(3, "W", np.array([W] * 3))  # (the fixture's weights again)
    with pytest.raises(ValueError, match="constraints_set: unknown field 'lsbx'"):
        batch.constraints_set(1, 3, "lsbx", np.zeros(1))  # (acados: exit)
    with pytest.raises(NonFiniteError, match="ubu at stage 3: expected no NaN"):
        batch.set_all(3, "ubu", np.full((3, 1), np.nan))  # (batch solver: no check in C)
    with pytest.raises(NonFiniteError, match="x at stage 3: expected finite values"):
        batch.set_all(3, "x", np.full((3, 4), np.inf))
    for call in (lambda: batch.set_all(3, "x", np.zeros((3, 4)) + 1j),
                 lambda: batch.set_iterate(np.zeros((3, 21, 4)) + 1j, np.zeros((3, 20, 1))),
                 lambda: batch.solve_for_x0(np.zeros((3, 4)) + 1j)):
        with pytest.raises(TypeError, match="expected real numbers, got complex values"):
            call()  # (numpy dropped the imaginary part with a warning)
    with pytest.raises(ValueError, match="pi at stage 20: expected a stage < N"):
        batch.set_all(batch.N, "pi", np.ones((3, 0)))  # (acados' batch set: exit)
    for bad in (0, 10**6, True):
        with pytest.raises(ValueError, match=r"num_threads: expected an int in \[1, 1024\]"):
            batch.num_threads = bad  # (10**6 OpenMP threads: a segmentation fault)
    with pytest.raises(ValueError, match="cost_set: unknown field 'Q'"):
        batch.cost_set(1, 3, "Q", np.eye(4))
    with pytest.raises(IndexError, match=r"stage: expected an int in \[0, N\]"):
        batch.cost_set(1, -1, "yref", np.zeros(5))


def test_backend_choice():
    """An unknown backend is refused on every acados; ``"batch"`` is built where acados has
    ``AcadosOcpBatchSolver`` and refused, saying so, where it has not."""
    with pytest.raises(ValueError, match="backend"):
        BatchResidualLearningMPC(ocp_for("SQP_RTI"), 2, B_RES, Recording(), backend="gpu")
    if _compat.has_batch_solver():
        batch = BatchResidualLearningMPC(ocp_for("SQP_RTI"), 2, B_RES, Recording(),
                                         backend="batch")
        assert batch.backend == "batch"
        U0 = batch.solve_for_x0(X0[:2])
        assert U0.shape == (2, 1) and np.all(np.isfinite(U0))
    else:
        with pytest.raises(NotImplementedError, match="AcadosOcpBatchSolver"):
            BatchResidualLearningMPC(ocp_for("SQP_RTI"), 2, B_RES, Recording(),
                                     backend="batch")


@pytest.mark.parametrize("backend", BACKENDS)
def test_stage_parameters_and_batched_setters_per_instance(backend):
    """Each instance its own pole mass (the OCP parameter), set for all instances and stages
    at once, its own reference (set_all) and initial guess: equal to controllers given the
    same numbers one by one."""
    def ocp():
        return cartpole_ocp(PAR, nlp_solver_type="SQP_RTI", pole_mass_parameter=True,
                            name="cartpole_p")

    masses = np.array([0.1, 0.3, 0.5])
    batch = BatchResidualLearningMPC(ocp(), N_BATCH, B_RES, Recording(), backend=backend)
    refs = [ResidualLearningMPC(ocp(), B_RES, Recording()) for _ in range(N_BATCH)]
    N = batch.N
    P = np.repeat(masses[:, None, None], N + 1, axis=1)
    batch.set_params(P)
    np.testing.assert_array_equal(batch.get_params(), P)
    Xg = np.zeros((N_BATCH, 4))
    Xg[:, 1] = [0.1, -0.1, 0.05]
    for k in range(N + 1):
        batch.set_all(k, "x", Xg)
    for k in range(N):
        batch.set_all(k, "yref", YREF)
    for i in range(N_BATCH):
        for k in range(N + 1):
            refs[i].set(k, "p", masses[i:i + 1])
            refs[i].set(k, "x", Xg[i])
        for k in range(N):
            refs[i].cost_set(k, "yref", YREF[i])
    for _ in range(3):
        U0 = batch.solve_for_x0(X0)
        X, U = batch.get_solution()
        for i in range(N_BATCH):
            u = refs[i].solve_for_x0(X0[i])
            Xr, Ur = refs[i].get_solution()
            np.testing.assert_allclose(X[i], Xr, atol=TOL, rtol=0)
            np.testing.assert_allclose(U0[i], u, atol=TOL, rtol=0)
    np.testing.assert_array_equal(batch.get(2, 3, "p"), [0.5])


@pytest.mark.parametrize("backend", BACKENDS)
def test_sqp_at_tight_tolerance_with_active_bounds_follows_each_controller(backend):
    """tol = 1e-10 with the input bound active: every instance takes the iterations and
    reaches the status of its own ResidualLearningMPC (which iterates as acados' SQP)."""
    def ocp():
        o = cartpole_ocp(PAR, nlp_solver_type="SQP", fmax=15.0)
        o.solver_options.tol = 1e-10
        o.solver_options.nlp_solver_max_iter = 60
        return o

    X0s = np.array([[0.0, 0.5, 0.0, 0.0], [0.1, -0.4, 0.3, 0.0], [0.0, 0.1, 0.0, 0.0]])
    batch = BatchResidualLearningMPC(ocp(), N_BATCH, B_RES, Recording(), backend=backend)
    refs = [ResidualLearningMPC(ocp(), B_RES, Recording()) for _ in range(N_BATCH)]
    U0 = batch.solve_for_x0(X0s, raise_on_failure=False)
    X, U = batch.get_solution()
    active = converged = 0
    for i in range(N_BATCH):
        refs[i].set(0, "lbx", X0s[i])
        refs[i].set(0, "ubx", X0s[i])
        status = refs[i].solve(raise_on_failure=False)
        Xr, Ur = refs[i].get_solution()
        assert batch.status[i] == status  # 0, or MAXITER for both
        converged += status == 0
        assert batch.get_stats()["sqp_iter_per_instance"][i] == refs[i].get_stats()["sqp_iter"]
        np.testing.assert_allclose(X[i], Xr, atol=TOL, rtol=0)
        np.testing.assert_allclose(U[i], Ur, atol=TOL, rtol=0)
        np.testing.assert_allclose(U0[i], Ur[0], atol=TOL, rtol=0)
        active += int(np.any(np.abs(Ur) >= 15.0 - 1e-6))
    assert converged >= 2 and active >= 2  # the bound is active in the converged solutions
