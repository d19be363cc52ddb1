"""The zero-order GP-MPC hook's quick way (one instance: Σ^d straight into its row) against
its general way and against the numpy backend: same update data bit for bit, the same
covariances and back-offs as the numpy reference (1e-12), settings changes configured, new
solvers called, a failed C status raised."""

from __future__ import annotations

import numpy as np
import pytest

from l4acados import ZeroOrderGPMPC
from l4acados.controllers.zero_order_gpmpc import PropagationError
from l4acados.models import CallableResidualModel, ResidualEvaluation
from test_zero_order_gpmpc import A_LIN, B_D, B_LIN, K_FB, P_SAT, linear_ocp


def _varying_covariance(z: np.ndarray) -> np.ndarray:
    """Σ^d at each stage from its (x, u): different at every stage and iterate."""
    return (1e-3 * (1.0 + z[:, 0] ** 2 + 0.5 * z[:, 1] ** 2 + 0.1 * z[:, 2] ** 2))[:, None, None]


@pytest.fixture(scope="module")
def zo(cache_dir):
    model = CallableResidualModel(
        lambda z: np.zeros((z.shape[0], 1)), lambda z: np.zeros((z.shape[0], 1, 3)),
        covariance=_varying_covariance, input_dim=3, output_dim=1)
    return ZeroOrderGPMPC(linear_ocp("SQP_RTI"), B_D, model, probability=P_SAT,
                          cache_dir=cache_dir)


class _Counting:
    """A solver seen through the Cython-like interface (no ``shared_lib``): its
    ``custom_update`` counted, optionally answering a failure status."""

    def __init__(self, solver, fail: float = 0.0):
        self._solver, self.fail, self.calls = solver, fail, 0

    def custom_update(self, data: np.ndarray) -> int:
        self.calls += 1
        status = self._solver.custom_update(data)
        if self.fail and data[0] == 2.0:
            data[1] = self.fail
            return int(self.fail)
        return status

    def __getattr__(self, name):
        if name == "shared_lib":
            raise AttributeError(name)
        return getattr(self._solver, name)


def _steps(zo, n=5):
    x = np.array([0.1, 0.0])
    for _ in range(n):
        zo.preparation()
        yield
        u = zo.solve_for_x0(x)
        x = A_LIN @ x + B_LIN @ u


class _NotPlain(np.ndarray):
    """A covariance that is not a plain ``ndarray``: the hook writes it the general way."""


def test_quick_way_equals_general_way_and_numpy(zo):
    hook = zo._hook
    rng = np.random.default_rng(3)
    for step in _steps(zo, 6):
        del step
        quick = hook._upd[0].copy()
        S_c, beta_c = zo.get_covariances(), zo.get_backoffs()
        # the general way (the fancy-indexed write of any instances) on the same
        # evaluation: the same update data bit for bit
        ev = zo.last_evaluation
        general = ResidualEvaluation(ev.value, ev.jacobian, ev.covariance.view(_NotPlain))
        hook._upd[0, hook._sd_sl] = np.nan
        hook.after_preparation(zo, np.array([0]), None, general)  # (Z unused)
        np.testing.assert_array_equal(hook._upd[0], quick)
        # the numpy backend at the same iterate (same QP, same covariance evaluation)
        zo.backend = "numpy"
        zo.preparation()
        zo.backend = "c"
        np.testing.assert_allclose(zo.get_covariances(), S_c, rtol=0, atol=1e-12)
        for key, b in zo.get_backoffs().items():
            np.testing.assert_allclose(b, beta_c[key], rtol=0, atol=1e-12)
        # settings changed between steps reach the C update on the quick way
        zo.set_process_noise(10.0 ** rng.uniform(-5, -3) * np.eye(2))
        zo.set_feedback_gain(K_FB * rng.uniform(0.5, 1.5))
    zo.set_process_noise(1e-4 * np.eye(2))
    zo.set_feedback_gain(K_FB)


def test_quick_way_calls_the_solvers_attached_and_raises_their_status(zo):
    hook = zo._hook
    solver = hook.solvers[0]
    try:
        counting = _Counting(solver)
        hook.attach([counting])
        zo.preparation()
        assert counting.calls >= 1
        before = counting.calls
        zo.preparation()
        assert counting.calls == before + 1  # one C call per update
        hook.attach([_Counting(solver, fail=-4.0)])
        with pytest.raises(PropagationError, match="status -4"):
            zo.preparation()
    finally:
        hook.attach([solver])
    zo.preparation()  # the real solver again
    assert hook.solvers[0] is solver and len(hook._calls) == 1
