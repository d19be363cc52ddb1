"""FiniteDifferenceResidualModel agrees with an analytic Jacobian to 1e-5 and calls the
black box once per evaluation (all perturbations stacked into one batch)."""

from __future__ import annotations

import numpy as np
import pytest

from l4acados.models import CallableResidualModel, FiniteDifferenceResidualModel


def g(z):
    x, y, w = z[:, 0], z[:, 1], z[:, 2]
    return np.stack([np.sin(x) * y, np.exp(0.3 * w) + x * y**2, np.tanh(w - x)], axis=1)


def g_jac(z):
    x, y, w = z[:, 0], z[:, 1], z[:, 2]
    J = np.zeros((z.shape[0], 3, 3))
    J[:, 0, 0], J[:, 0, 1] = np.cos(x) * y, np.sin(x)
    J[:, 1, 0], J[:, 1, 1], J[:, 1, 2] = y**2, 2 * x * y, 0.3 * np.exp(0.3 * w)
    s = 1 - np.tanh(w - x) ** 2
    J[:, 2, 0], J[:, 2, 2] = -s, s
    return J


@pytest.mark.parametrize("scheme,step,tol", [("central", 1e-5, 1e-8), ("forward", 1e-7, 1e-5)])
def test_matches_analytic_jacobian(scheme, step, tol):
    rng = np.random.default_rng(0)
    z = rng.normal(size=(17, 3)) * 2.0
    calls = []

    def counted(zz):
        calls.append(zz.shape)
        return g(zz)

    fd = FiniteDifferenceResidualModel(counted, step=step, scheme=scheme)
    exact = CallableResidualModel(g, g_jac)
    ev, ref = fd.evaluate(z), exact.evaluate(z)
    np.testing.assert_allclose(ev.value, ref.value, rtol=0, atol=1e-14)
    err = np.abs(ev.jacobian - ref.jacobian) / np.maximum(1.0, np.abs(ref.jacobian))
    assert err.max() < tol
    assert len(calls) == 1
    assert calls[0] == ((7 if scheme == "central" else 4) * 17, 3)


def test_invalid_options():
    with pytest.raises(ValueError, match="positive"):
        FiniteDifferenceResidualModel(g, step=0.0)
    with pytest.raises(ValueError, match="central"):
        FiniteDifferenceResidualModel(g, scheme="backward")
    with pytest.raises(TypeError, match="callable"):
        FiniteDifferenceResidualModel(3)
