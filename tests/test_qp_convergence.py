"""Unconverged QPs made visible: counted and warned about, with acados' statuses unchanged.

acados applies the step of a QP that stopped at ``qp_solver_iter_max`` (QP status 2) and
reports status 0, in SQP-RTI as in SQP. The controllers keep that status (equivalence) and
count such QPs per solve (``get_stats()["qp_unconverged"]``) and in total
(``qp_unconverged_total``, ``reset_qp_unconverged()``), with one
:class:`~l4acados.QPNotConvergedWarning` per run of them.

The problem: the cart-pole of ``test_sqp_equivalence`` with the analytic residual (DISCRETE
dynamics ``RK4(f) + B g`` for plain acados, a residual model for ours), its input bound and
tip constraint active. QP tolerances of 1e-15 (set at run time, same build) cannot be met by
HPIPM's interior point iterations: every QP stops at ``qp_solver_iter_max``, which acados'
own statistics confirm at every step; the default tolerances give converged QPs.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from _analytic_residual import B_RES, g_jac, g_numpy
from _pair import solve_both
from l4acados import (
    BatchResidualLearningMPC,
    BatchZeroOrderGPMPC,
    QPNotConvergedWarning,
    ResidualLearningMPC,
    ZeroOrderGPMPC,
    _compat,
)
from l4acados.build import build_ocp_solver
from l4acados.models import CallableResidualModel
from test_sqp_equivalence import (
    X0,
    N,
    discrete_nominal_ocp,
    discrete_reference_ocp,
    true_step_residual,
)

STEPS = 4
TIGHT = 1e-15  # no interior point method reaches it: every QP stops at its iteration limit
ATOL = 1e-10
QP_MAXITER = 2  # acados' QP status for "qp_solver_iter_max reached"


def _model():
    return CallableResidualModel(g_numpy, g_jac, input_dim=5, output_dim=2)


def _qp_tol(solver, tol: float) -> None:
    for f in ("stat", "eq", "ineq", "comp"):
        solver.options_set(f"qp_tol_{f}", tol)


def _ours(typ: str) -> ResidualLearningMPC:
    return ResidualLearningMPC(discrete_nominal_ocp(typ), B=B_RES, residual_model=_model())


def _ref(typ: str):
    return build_ocp_solver(discrete_reference_ocp(typ), use_cython=False)[0]


def _qp_warnings(record) -> list[warnings.WarningMessage]:
    return [w for w in record if issubclass(w.category, QPNotConvergedWarning)]


def _ref_qp(ref) -> tuple[int, int]:
    """(qp_status, qp_iter) of plain acados' last RTI QP, from its own statistics."""
    S = ref.get_stats("statistics")
    return int(S[1, -1]), int(S[2, -1])


@pytest.fixture(scope="module")
def built():
    """Every solver built once (the build cache gives fresh ones per test)."""
    for typ in ("SQP_RTI", "SQP"):
        _ref(typ)
    _ours("SQP_RTI")


def _rti_closed_loop(ref, mpc, steps: int = STEPS):
    """Steps of both side by side: statuses equal, iterates equal to ATOL; returns per step
    (status, plain acados' QP status, our qp_unconverged, our qp_status list)."""
    x, out = X0.copy(), []
    for _ in range(steps):
        status_ref, status = solve_both(ref, mpc, x)
        assert status == status_ref
        X, U = mpc.get_solution()
        np.testing.assert_allclose(X, [ref.get(k, "x") for k in range(N + 1)], atol=ATOL,
                                   rtol=0)
        np.testing.assert_allclose(U, np.reshape([ref.get(k, "u") for k in range(N)], U.shape),
                                   atol=ATOL, rtol=0)
        stats = mpc.get_stats()
        assert stats["qp_unconverged"] == mpc.get_stats("qp_unconverged")
        assert (stats["qp_status"][0], stats["qp_iter"][0]) == tuple(
            mpc.solver.get_stats("statistics")[1:3, -1])
        out.append((status, _ref_qp(ref)[0], stats["qp_unconverged"],
                    stats["qp_status"].tolist()))
        x = true_step_residual(x, U[0])
    return out


def test_rti_qps_at_the_limit_are_counted_and_warned_once(built):
    """Every RTI QP stops at the limit (acados says so): status 0 as acados', iterates as
    acados', one count per step, the total over the steps, one warning at the caller."""
    ref, mpc = _ref("SQP_RTI"), _ours("SQP_RTI")
    _qp_tol(ref, TIGHT)
    _qp_tol(mpc, TIGHT)
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        steps = _rti_closed_loop(ref, mpc)
    assert steps == [(0, QP_MAXITER, 1, [QP_MAXITER])] * STEPS
    assert mpc.qp_unconverged_total == mpc.get_stats("qp_unconverged_total") == STEPS
    ours = _qp_warnings(record)
    assert len(ours) == 1
    assert ours[0].filename.endswith("_pair.py")  # the caller's line (solve_both's solve)
    assert "QP status 2" in str(ours[0].message)


def test_converged_qps_count_nothing_and_do_not_warn(built):
    ref, mpc = _ref("SQP_RTI"), _ours("SQP_RTI")
    with warnings.catch_warnings():
        warnings.simplefilter("error", QPNotConvergedWarning)
        steps = _rti_closed_loop(ref, mpc)
    assert steps == [(0, 0, 0, [0])] * STEPS
    assert mpc.qp_unconverged_total == 0


def test_every_run_of_unconverged_qps_warns_once(built):
    """Unconverged, converged, unconverged: two warnings (one per run), exact counts."""
    ref, mpc = _ref("SQP_RTI"), _ours("SQP_RTI")
    seen = []
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        for tol, expect in ((TIGHT, QP_MAXITER), (1e-8, 0), (TIGHT, QP_MAXITER)):
            _qp_tol(ref, tol)
            _qp_tol(mpc, tol)
            for status, qp_ref, count, _ in _rti_closed_loop(ref, mpc, 2):
                assert (status, qp_ref, count) == (0, expect, int(expect != 0))
            seen.append(len(_qp_warnings(record)))
    assert seen == [1, 1, 2]
    assert mpc.qp_unconverged_total == 4


def test_reset_clears_the_total_and_warns_again(built):
    mpc = _ours("SQP_RTI")
    _qp_tol(mpc, TIGHT)
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        for _ in range(3):
            mpc.solve_for_x0(X0)
        assert (mpc.qp_unconverged_total, mpc.get_stats("qp_unconverged")) == (3, 1)
        mpc.reset_qp_unconverged()
        assert mpc.qp_unconverged_total == 0
        assert mpc.get_stats("qp_unconverged") == 1  # the last solve's count stays
        mpc.solve_for_x0(X0)
        assert (mpc.qp_unconverged_total, mpc.get_stats("qp_unconverged")) == (1, 1)
    assert len(_qp_warnings(record)) == 2  # the first run, and the one after the reset
    mpc.reset_stats()
    assert mpc.get_stats()["qp_unconverged"] == 0
    assert mpc.qp_unconverged_total == 1


def test_a_failed_qp_is_counted_not_warned_about(built):
    """An infeasible initial state: the QP fails and acados says so (status 4): counted,
    no warning (the status tells already)."""
    ref, mpc = _ref("SQP_RTI"), _ours("SQP_RTI")
    x0 = np.array([1.6, 0.9, 0.0, 0.0])  # |p + l sin θ| <= 2 cannot hold at stage 0
    with warnings.catch_warnings():
        warnings.simplefilter("error", QPNotConvergedWarning)
        status_ref, status = solve_both(ref, mpc, x0)
    assert status == status_ref == 4
    assert mpc.get_stats()["qp_status"][0] == _ref_qp(ref)[0] != 0
    assert (mpc.get_stats("qp_unconverged"), mpc.qp_unconverged_total) == (1, 1)


def test_sqp_counts_every_iterations_qp_as_acados_reports_it(built):
    """SQP: every QP of the loop at the limit, as acados' SQP's own statistics say; the
    status stays acados' (0: the NLP converged)."""
    ref, mpc = _ref("SQP"), _ours("SQP")
    _qp_tol(ref, TIGHT)
    mpc.options_set("qp_tol_stat", TIGHT)
    for f in ("eq", "ineq", "comp"):
        mpc.options_set(f"qp_tol_{f}", TIGHT)
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        status_ref, status = solve_both(ref, mpc, X0)
    assert status == status_ref == 0
    qp_ref = ref.get_stats("statistics")[5, 1:]
    stats = mpc.get_stats()
    np.testing.assert_array_equal(stats["qp_status"], qp_ref)
    assert stats["sqp_iter"] == qp_ref.size >= 2
    assert stats["qp_unconverged"] == np.count_nonzero(qp_ref) == qp_ref.size
    assert mpc.qp_unconverged_total == qp_ref.size
    assert len(_qp_warnings(record)) == 1


def test_batch_counts_per_instance(built):
    """Only instance 1 has the unreachable tolerance: only it is counted and named."""
    batch = BatchResidualLearningMPC(discrete_nominal_ocp("SQP_RTI"), 3, B=B_RES,
                                     residual_model=_model())
    _qp_tol(batch.solvers[1], TIGHT)
    X0s = np.tile(X0, (3, 1))
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        for _ in range(STEPS):
            res = batch.solve_for_x0(X0s)
            assert res.shape == (3, 1)
            assert batch.status.tolist() == [0, 0, 0]
            truth = [int(s.get_stats("statistics")[1, -1]) for s in batch.solvers]
            assert truth == [0, QP_MAXITER, 0]
            assert batch.get_stats("qp_unconverged").tolist() == [0, 1, 0]
    assert batch.qp_unconverged_total.tolist() == [0, STEPS, 0]
    assert batch.get_stats()["qp_unconverged_total"].tolist() == [0, STEPS, 0]
    ours = _qp_warnings(record)
    assert len(ours) == 1 and "instance 1:" in str(ours[0].message)
    batch.reset_qp_unconverged()
    assert batch.qp_unconverged_total.tolist() == [0, 0, 0]


def test_zero_order_gpmpc_fronts_count_as_well():
    """The zoGPMPC fronts (covariance hook between the phases) run the same feedback. One
    interior point iteration (``qp_solver_iter_max = 1``) cannot solve their QPs with the
    state bound active: every QP is counted, status 0 as acados gives it."""
    from test_zero_order_gpmpc import A_LIN, B_D, B_LIN, ConstantCovariance, linear_ocp

    def ocp():
        o = linear_ocp("SQP_RTI", name="zo_qpit")
        o.solver_options.qp_solver_iter_max = 1
        return o

    model = ConstantCovariance().model
    zo = ZeroOrderGPMPC(ocp(), B_D, model, probability=0.95)
    batch = BatchZeroOrderGPMPC(ocp(), 2, B_D, model, probability=0.95, backend="list")
    x = np.zeros(2)
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        for _ in range(3):
            u = zo.solve_for_x0(x)
            batch.solve_for_x0(np.stack([x, x]))
            assert zo.status.tolist() == [0] and batch.status.tolist() == [0, 0]
            assert zo.get_stats()["qp_status"].tolist() == [QP_MAXITER]
            x = A_LIN @ x + B_LIN @ u
    assert [int(s.get_stats("statistics")[1, -1]) for s in batch.solvers] == [QP_MAXITER] * 2
    assert zo.qp_unconverged_total == 3
    assert batch.qp_unconverged_total.tolist() == [3, 3]
    ours = _qp_warnings(record)
    assert len(ours) == 2 and "instances 0, 1:" in str(ours[1].message)


def test_without_a_pointer_the_status_comes_from_get_stats(built, monkeypatch):
    """The Cython interface has no pointer to acados' table: get_stats gives the status."""
    mpc = _ours("SQP_RTI")
    monkeypatch.setattr(_compat, "rti_stat_view", lambda solver: None)
    mpc._qp_bind(0)
    assert not isinstance(mpc._qp_tables[0], np.ndarray)
    _qp_tol(mpc, TIGHT)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", QPNotConvergedWarning)
        for _ in range(2):
            assert mpc.solve_for_x0(X0).shape == (1,)
        assert mpc.qp_unconverged_total == 2
        assert mpc.get_stats()["qp_status"].tolist() == [QP_MAXITER]
        _qp_tol(mpc, 1e-8)
        mpc.solve_for_x0(X0)
    assert (mpc.get_stats("qp_unconverged"), mpc.qp_unconverged_total) == (0, 2)


def _address(table) -> int:
    return np.frombuffer(table, dtype=np.uint8).ctypes.data


def test_the_cython_interface_counts_through_get_stats():
    """A Cython solver (no pointer to acados' table): the same counts, via get_stats."""
    from l4acados.examples.pendulum.model import cartpole_ocp

    zero = CallableResidualModel(lambda z: np.zeros((z.shape[0], 4)),
                                 lambda z: np.zeros((z.shape[0], 4, 5)), input_dim=5,
                                 output_dim=4)
    mpc = ResidualLearningMPC(cartpole_ocp(nlp_solver_type="SQP_RTI"), residual_model=zero,
                              use_cython=True)  # (test_equivalence's Cython build)
    assert not isinstance(mpc._qp_tables[0], np.ndarray)
    _qp_tol(mpc, TIGHT)
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        for _ in range(2):
            mpc.solve_for_x0(np.array([0.0, np.pi / 6, 0.0, 0.0]))
            assert mpc.get_stats()["qp_status"].tolist() == [QP_MAXITER]
    assert (mpc.status[0], mpc.qp_unconverged_total, len(_qp_warnings(record))) == (0, 2, 1)


def test_a_recreated_solver_memory_is_read_anew(built):
    """acados re-creates the solver memory in update_qp_solver_cond_N: the engine reads the
    new statistics table (not the freed one), the counts stay exact."""
    mpc = _ours("SQP_RTI")
    _qp_tol(mpc, TIGHT)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", QPNotConvergedWarning)
        mpc.solve_for_x0(X0)
        old = _address(mpc._qp_tables[0])
        mpc.solver.update_qp_solver_cond_N(N // 2)
        _qp_tol(mpc, TIGHT)
        mpc.solve_for_x0(X0)
    view, index = _compat.rti_stat_view(mpc.solver)
    assert _address(mpc._qp_tables[0]) == _address(view) + 8 * index != old
    assert mpc.get_stats()["qp_status"].tolist() == [QP_MAXITER]
    assert mpc.qp_unconverged_total == 2


def test_checks_can_be_switched_off(built):
    mpc = _ours("SQP_RTI")
    _qp_tol(mpc, TIGHT)
    mpc.check_qp_convergence = False
    with warnings.catch_warnings():
        warnings.simplefilter("error", QPNotConvergedWarning)
        assert mpc.solve() == 0
    assert mpc.get_stats("qp_unconverged") is None
    assert mpc.get_stats()["qp_unconverged_total"] is None
    assert mpc.get_stats()["qp_status"].tolist() == [QP_MAXITER]  # acados' own, as before
    with pytest.raises(TypeError, match="check_qp_convergence"):
        mpc.check_qp_convergence = 1
    with pytest.raises(KeyError, match="unknown field 'qp_unconverge'"):
        mpc.get_stats("qp_unconverge")


@pytest.mark.parametrize("use_cython", [False, True], ids=["ctypes", "cython"])
def test_the_exchange_hands_the_qp_status_with_the_feedback(built, use_cython):
    """The C exchange's feedback writes the QP's (qp_status, qp_iter) from acados' table and
    flags a QP status != 0 in the status slot: what the single controller counts (without a
    Python read of the table), on either interface; the status itself stays acados'."""
    from l4acados._exchange import QP_UNCONVERGED

    mpc = ResidualLearningMPC(discrete_nominal_ocp("SQP_RTI"), B=B_RES, residual_model=_model(),
                              use_cython=use_cython)
    be = mpc._be
    for tol, flagged in ((TIGHT, True), (1e-8, False)):
        _qp_tol(mpc, tol)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", QPNotConvergedWarning)
            mpc.preparation()
            raw = be.feedback1()
        S = mpc.solver.get_stats("statistics")
        np.testing.assert_array_equal(be.last_qp, S[1:3, -1])
        assert bool(be.last_qp[0] == QP_MAXITER) is flagged and be.last_qp[1] >= 1
        assert raw == (QP_UNCONVERGED if flagged else 0)
        mpc._prepared[0] = mpc._any_prepared = False
    mpc.preparation()
    assert mpc.feedback() == 0 and mpc.get_stats("qp_unconverged") == 0
