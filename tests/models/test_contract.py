"""The contract every ResidualModel must satisfy, run over the lists in ``conftest.py``.

Shapes and dtypes, batched == one stage at a time, Jacobian == central finite
differences (a finite-difference model: == its analytic Jacobian), and the input/output
checks of :meth:`ResidualModel.evaluate`.
"""

from __future__ import annotations

import numpy as np
import pytest

from l4acados.errors import NonFiniteError, ResidualShapeError

N = 4


def _points(nz: int, n: int = N, seed: int = 0) -> np.ndarray:
    return 0.8 * np.random.default_rng(seed).standard_normal((n, nz))


def _central_differences(model, z: np.ndarray, step: float = 1e-6) -> np.ndarray:
    """``(N, ng, nz)`` from one batched value-only call on ``2 nz N`` perturbed rows."""
    n, nz = z.shape
    h = step * np.maximum(1.0, np.abs(z))  # (N, nz)
    shift = np.eye(nz)[:, None, :] * h[None]  # (nz, N, nz)
    rows = np.concatenate([z[None] + shift, z[None] - shift]).reshape(-1, nz)
    out = model.evaluate(rows, jacobian=False).value.reshape(2, nz, n, -1)
    diff = (out[0] - out[1]) / (2.0 * h.T[:, :, None])  # (nz, N, ng)
    return np.transpose(diff, (1, 2, 0))


def test_shapes_and_dtypes(contract_case):
    model, nz, ng, supports_cov = contract_case
    assert model.input_dim == nz
    ev = model.evaluate(_points(nz), jacobian=True, covariance=supports_cov)
    assert ev.value.shape == (N, ng)
    assert ev.jacobian is not None and ev.jacobian.shape == (N, ng, nz)
    for arr in (ev.value, ev.jacobian):
        assert arr.dtype == np.float64 and arr.flags.c_contiguous
    assert model.output_dim in (None, ng)
    if supports_cov:
        assert ev.covariance.shape == (N, ng, ng) and ev.covariance.dtype == np.float64
        np.testing.assert_allclose(ev.covariance, np.transpose(ev.covariance, (0, 2, 1)),
                                   atol=1e-12)
        assert np.all(np.linalg.eigvalsh(ev.covariance) >= -1e-10)
    else:
        assert ev.covariance is None
        with pytest.raises(TypeError, match="covariance"):
            model.evaluate(_points(nz), covariance=True)


def test_value_only_call_matches(contract_case):
    model, nz, _, _ = contract_case
    z = _points(nz)
    full = model.evaluate(z, jacobian=True)
    value_only = model.evaluate(z, jacobian=False)
    assert value_only.jacobian is None
    np.testing.assert_allclose(value_only.value, full.value, rtol=1e-12, atol=1e-12)


def test_batched_equals_looped(contract_case):
    model, nz, _, supports_cov = contract_case
    z = _points(nz)
    batched = model.evaluate(z, jacobian=True, covariance=supports_cov)
    for k in range(N):
        row = model.evaluate(z[k:k + 1], jacobian=True, covariance=supports_cov)
        np.testing.assert_allclose(row.value[0], batched.value[k], rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(row.jacobian[0], batched.jacobian[k], rtol=1e-10,
                                   atol=1e-12)
        if supports_cov:
            np.testing.assert_allclose(row.covariance[0], batched.covariance[k], rtol=1e-10,
                                       atol=1e-12)


def test_jacobian_matches_finite_differences(contract_case):
    model, nz, _, _ = contract_case
    z = _points(nz, seed=1)
    jac = model.evaluate(z, jacobian=True).jacobian
    analytic = getattr(model, "analytic_jacobian", None)
    if analytic is not None:  # a finite-difference model: against the analytic Jacobian
        ref = analytic(z)
        np.testing.assert_allclose(jac, ref, rtol=0, atol=1e-8 * max(1.0, np.abs(ref).max()))
        return
    fd = _central_differences(model, z)
    scale = max(1.0, float(np.abs(fd).max()))
    np.testing.assert_allclose(jac, fd, rtol=1e-5, atol=1e-5 * scale)


def test_wrong_feature_dimension_raises(contract_case):
    model, nz, _, _ = contract_case
    with pytest.raises(ResidualShapeError, match=rf"expected shape \(N, {nz}\)"):
        model.evaluate(_points(nz + 1))
    with pytest.raises(ResidualShapeError):
        model.evaluate(_points(nz)[0])  # one stage must still be (1, nz)


def test_nonfinite_input_raises(contract_case):
    model, nz, _, _ = contract_case
    z = _points(nz)
    z[1, -1] = np.nan
    with pytest.raises(NonFiniteError, match="finite"):
        model.evaluate(z)


@pytest.mark.parametrize("jacobian", [False, True])
def test_nonfinite_output_raises(nonfinite_case, jacobian):
    model, nz = nonfinite_case
    with pytest.raises(NonFiniteError, match="value"):
        model.evaluate(_points(nz), jacobian=jacobian)
