"""The engine's public read-outs that no other test reads: ``get_residuals`` (against plain
acados on the same NLP), ``read_iterates``, ``solver_phase`` and ``last_evaluations``, for
one controller and a batch."""

from __future__ import annotations

import numpy as np
import pytest

from _pair import solve_both
from l4acados import BatchResidualLearningMPC, ResidualLearningMPC
from l4acados.build import build_ocp_solver
from l4acados.examples.nn_benchmark.problem import DoubleIntegratorProblem, double_integrator_ocp
from l4acados.models import CallableResidualModel

N = 8
PROBLEM = DoubleIntegratorProblem(N=N, u_max=1.5)  # (the input bound active from X0)
X0 = np.array([1.0, 0.5])


def zero_model() -> CallableResidualModel:
    """g ≡ 0 (the NLP is plain acados' nominal one), with a Jacobian."""
    return CallableResidualModel(lambda z: np.zeros((z.shape[0], 1)),
                                 lambda z: np.zeros((z.shape[0], 1, 3)), input_dim=3,
                                 output_dim=1)


def sin_model() -> CallableResidualModel:
    return CallableResidualModel(lambda z: 0.3 * np.sin(z[:, 1:2] + z[:, 2:3]),
                                 lambda z: np.concatenate(
                                     [np.zeros((z.shape[0], 1, 1)),
                                      np.repeat(0.3 * np.cos(z[:, 1:2] + z[:, 2:3])[:, :, None],
                                                2, axis=2)], axis=2),
                                 input_dim=3, output_dim=1)


@pytest.fixture(scope="module")
def ocp():
    return double_integrator_ocp(PROBLEM, name="di_access")


def test_get_residuals_equal_plain_acados(ocp):
    ref = build_ocp_solver(ocp, use_cython=False)[0]
    mpc = ResidualLearningMPC(ocp, PROBLEM.B_d, zero_model())
    x = X0
    for _ in range(3):
        assert solve_both(ref, mpc, x) == (0, 0)
        R = mpc.get_residuals()
        assert R.shape == (4,)
        np.testing.assert_allclose(R, np.ravel(ref.get_residuals(recompute=True)), rtol=0,
                                   atol=1e-12)
        x = np.array(ref.get(1, "x"))
    assert R.max() > 0.0  # (one RTI step from the shifted guess: not a KKT point)


def test_read_iterates_and_last_evaluations(ocp):
    model = sin_model()
    mpc = ResidualLearningMPC(ocp, PROBLEM.B_d, model)
    mpc.set(3, "u", np.array([0.7]))
    mpc.preparation()
    Z = mpc.read_iterates()
    assert Z.shape == (1, N, 3)
    X, U = mpc.get_solution()
    np.testing.assert_array_equal(Z[0], np.hstack([X[:N], U]))
    assert Z[0, 3, 2] == 0.7
    (term, ev), = mpc.last_evaluations.items()
    assert ev is mpc.last_evaluation
    want = model.evaluate(Z[0])
    np.testing.assert_array_equal(ev.value, want.value)
    np.testing.assert_array_equal(ev.jacobian, want.jacobian)
    Z[0, 0, 0] = 99.0  # a copy
    assert mpc.read_iterates()[0, 0, 0] != 99.0
    mpc.feedback()


def test_batch_read_outs(ocp):
    batch = BatchResidualLearningMPC(ocp, 3, PROBLEM.B_d, sin_model())
    X0s = np.array([X0, -X0, 0.5 * X0])
    batch.solve_for_x0(X0s)
    R = batch.get_residuals()
    assert R.shape == (3, 4)
    for i, s in enumerate(batch.solvers):
        np.testing.assert_array_equal(R[i], np.ravel(s.get_residuals(recompute=True)))
    Z = batch.read_iterates()
    X, U = batch.get_solution()
    assert Z.shape == (3, N, 3)
    np.testing.assert_array_equal(Z, np.concatenate([X[:, :N], U], axis=2))
    assert not np.allclose(Z[0], Z[1])
    ev = batch.last_evaluation
    assert ev.value.shape == (3 * N, 1)  # the stacked rows, instance-major


def test_solver_phase(ocp):
    mpc = ResidualLearningMPC(ocp, PROBLEM.B_d, sin_model())
    mpc.solve_for_x0(X0)
    P = mpc.stage_parameters()
    X_before = mpc.get_solution()[0]
    st = mpc.solver_phase(1)
    assert st.shape == (1,) and st[0] == 0
    st = mpc.solver_phase(2)
    assert st[0] == 0
    np.testing.assert_array_equal(mpc.stage_parameters(), P)  # acados alone: no packing
    assert not np.array_equal(mpc.get_solution()[0], X_before)  # but a QP step was taken
    for bad in (0, 3, "1"):
        with pytest.raises(ValueError, match="rti_phase: expected 1 or 2"):
            mpc.solver_phase(bad)
