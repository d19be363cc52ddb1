"""BatchZeroOrderGPMPC: one model call with covariance for all instances; per instance the
propagation and tightening in C equal an independent ZeroOrderGPMPC to 1e-10."""

from __future__ import annotations

import numpy as np
import pytest

from l4acados import BatchZeroOrderGPMPC, ZeroOrderGPMPC, _compat
from l4acados.errors import PropagationError
from l4acados.models import CallableResidualModel
from test_zero_order_gpmpc import K_FB, linear_ocp

TOL = 1e-10
BACKENDS = ["list"] + (["batch"] if _compat.has_batch_solver() else [])
N_BATCH = 3
B_D = np.array([[0.0], [1.0]])
X0 = np.array([[0.0, 0.0], [0.3, 0.2], [-0.2, 0.5]])


def model(calls=None):
    """A z-dependent mean and covariance (like a GP's), recording call shapes."""
    def fun(z):
        if calls is not None:
            calls.append(z.shape)
        return 0.05 * np.sin(z[:, :1])

    def jac(z):
        J = np.zeros((z.shape[0], 1, 3))
        J[:, 0, 0] = 0.05 * np.cos(z[:, 0])
        return J

    def cov(z):
        return (2e-3 * (1.0 + z[:, 0] ** 2))[:, None, None]

    return CallableResidualModel(fun, jac, covariance=cov, input_dim=3, output_dim=1)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("typ", ["SQP_RTI", "SQP"])
def test_instances_equal_independent_zero_order_gpmpc(typ, backend):
    calls = []
    batch = BatchZeroOrderGPMPC(linear_ocp(typ), N_BATCH, B_D, model(calls), probability=0.95,
                                backend=backend)
    assert batch.batch.backend == backend
    refs = [ZeroOrderGPMPC(linear_ocp(typ), B_D, model(), probability=0.95)
            for _ in range(N_BATCH)]
    for i in range(N_BATCH):
        P0 = (i + 1) * 1e-3 * np.eye(2)
        batch.set_initial_covariance(i, P0)
        refs[i].set_initial_covariance(P0)
        refs[i].set_feedback_gain(K_FB)
    batch.set_feedback_gain(K_FB)
    # instance 2 gets its own (nominal) state bound
    ub2 = np.array([0.6])
    for k in range(1, batch.N):
        batch.set(2, k, "ubx", ub2)
        refs[2].constraints_set(k, "ubx", ub2)
    X0s = X0.copy()
    for _ in range(4):
        calls.clear()
        U0 = batch.solve_for_x0(X0s)
        X, U = batch.get_solution()
        assert calls[0] == (N_BATCH * batch.N, 3)
        for i in range(N_BATCH):
            u = refs[i].solve_for_x0(X0s[i])
            Xr, Ur = refs[i].get_solution()
            np.testing.assert_allclose(X[i], Xr, atol=TOL, rtol=0)
            np.testing.assert_allclose(U[i], Ur, atol=TOL, rtol=0)
            np.testing.assert_allclose(U0[i], u, atol=TOL, rtol=0)
            np.testing.assert_allclose(batch.get_covariances(i), refs[i].get_covariances(),
                                       atol=TOL, rtol=0)
            br, bb = refs[i].get_backoffs(), batch.get_backoffs(i)
            for key in br:
                np.testing.assert_allclose(bb[key], br[key], atol=TOL, rtol=0)
        # the instances differ (own P0, own bound): the tightening is really per instance
        assert not np.allclose(batch.get_backoffs(0)["ubx"][1:batch.N],
                               batch.get_backoffs(2)["ubx"][1:batch.N])
        A = np.array([[1.0, 0.1], [0.0, 1.0]])
        Bu = np.array([[0.005], [0.1]])
        X0s = X0s @ A.T + U0 @ Bu.T


def test_errors():
    batch = BatchZeroOrderGPMPC(linear_ocp("SQP_RTI"), 2, B_D, model(), backend="list")
    with pytest.raises(PropagationError, match="instance 1"):
        batch.get_covariances(1)
    with pytest.raises(IndexError, match="n_batch = 2"):
        batch.set_initial_covariance(2, np.eye(2))
    with pytest.raises(ValueError, match="n_batch"):
        BatchZeroOrderGPMPC(linear_ocp("SQP_RTI"), 0, B_D, model())


def test_backoff_scaling_is_set_for_every_instance():
    """``set_backoff_scaling`` (shared with the single front): at the same iterate every
    instance's back-offs scale by the new γ over the old one, Φ⁻¹(0.95)."""
    batch = BatchZeroOrderGPMPC(linear_ocp("SQP_RTI"), 2, B_D, model(), probability=0.95,
                                backend="list")
    batch.solve_for_x0(X0[:2])
    X, U = batch.get_solution()

    def backoffs_at_the_iterate():
        batch.set_iterate(X, U)
        batch.preparation()
        return [batch.get_backoffs(i)["ubx"] for i in range(2)]

    before = backoffs_at_the_iterate()
    batch.set_backoff_scaling(2.0)
    after = backoffs_at_the_iterate()
    for b0, b1 in zip(before, after, strict=True):
        ok = np.isfinite(b0)
        assert ok.any() and np.all(b0[ok] > 0)
        np.testing.assert_allclose(b1[ok], b0[ok] * 2.0 / 1.6448536269514722, rtol=1e-12)


def test_set_all_checks_widths_and_records_nominal_bounds():
    """``set_all`` of the zoGPMPC batch: widths checked as the base front does (``x`` at
    stage 0 is ``(n_batch, nx)``), and the rows of a tightened field are each instance's
    nominal bound, as ``set(i, ...)`` per instance."""
    rows = BatchZeroOrderGPMPC(linear_ocp("SQP_RTI"), 2, B_D, model(), probability=0.95,
                               backend="list")
    each = BatchZeroOrderGPMPC(linear_ocp("SQP_RTI"), 2, B_D, model(), probability=0.95,
                               backend="list")
    from l4acados.errors import ShapeError

    with pytest.raises(ShapeError, match="x at stage 0"):
        rows.set_all(0, "x", np.zeros((2, 3)))
    ub = np.array([[0.6], [0.7]])
    for k in range(1, rows.N):
        rows.set_all(k, "ubx", ub)
        for i in range(2):
            each.set(i, k, "ubx", ub[i])
    U0 = rows.solve_for_x0(X0[:2])
    np.testing.assert_allclose(U0, each.solve_for_x0(X0[:2]), atol=TOL, rtol=0)
    for i in range(2):
        tb, bo = rows.get_tightened_bounds(i)["ubx"], rows.get_backoffs(i)["ubx"]
        k = np.arange(1, rows.N)
        assert np.all(bo[k] > 0)
        np.testing.assert_allclose(tb[k], ub[i] - bo[k], atol=1e-14, rtol=0)
        np.testing.assert_allclose(tb, each.get_tightened_bounds(i)["ubx"], atol=TOL, rtol=0)


def test_uncertainty_backend_switches_between_solves():
    """``uncertainty_backend`` (the single front's ``backend``): numpy and C give the same
    covariances at the same iterate; anything else is refused."""
    batch = BatchZeroOrderGPMPC(linear_ocp("SQP_RTI"), 2, B_D, model(), probability=0.95,
                                backend="list")
    batch.set_feedback_gain(K_FB)
    batch.solve_for_x0(X0[:2])
    X, U = batch.get_solution()

    def covariances_at_the_iterate():
        batch.set_iterate(X, U)
        batch.preparation()
        return [batch.get_covariances(i) for i in range(2)]

    c = covariances_at_the_iterate()
    batch.uncertainty_backend = "numpy"
    assert batch.uncertainty_backend == "numpy"
    numpy_ = covariances_at_the_iterate()
    for a, b in zip(c, numpy_, strict=True):
        assert np.abs(a).max() > 1e-6
        np.testing.assert_allclose(b, a, atol=TOL, rtol=0)
    with pytest.raises(ValueError, match="uncertainty_backend"):
        batch.uncertainty_backend = "cuda"
