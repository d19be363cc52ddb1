"""Faults in the model wrappers the other model tests let through (found by mutation).

- A selector matrix whose rows each have one non-zero entry that is not 1 (a scaling, a
  sign) is a matrix, not an index selection.
- Finite differences at inputs that are exactly zero (the step's floor ``max(1, |z_j|)``):
  finite and equal to the analytic Jacobian.
- ``step`` must be finite; a covariance asked of a callable model without one is a
  ``TypeError``, not a silent ``None``.
- A square feature matrix (``nf == nz``) that is not the identity: the JAX and PyTorch
  models apply the chain rule ``J_f S`` all the same.
- The Hessian's chain rule through a selection that repeats an input sums, not scatters.
"""

from __future__ import annotations

import numpy as np
import pytest

from l4acados.models import CallableResidualModel, FiniteDifferenceResidualModel
from l4acados.models.features import FeatureSelector

RNG = np.random.default_rng(17)
S_SQUARE = np.array([[0.5, -1.0, 0.0], [0.0, 2.0, 1.0], [1.0, 0.0, 0.3]])  # (nf, nz) = (3, 3)
W = np.array([[1.0, -2.0, 0.5], [0.3, 0.0, 1.0]])  # (ng, nf)


@pytest.mark.parametrize("S", [[[2.0, 0.0, 0.0], [0.0, 0.0, -1.0]],
                               [[0.0, 0.5, 0.0]],
                               [[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0]]])
def test_single_entry_rows_that_are_not_one_are_a_matrix(S):
    S = np.array(S)
    sel = FeatureSelector(S)
    assert sel.indices is None
    z = RNG.standard_normal((5, 3))
    np.testing.assert_array_equal(sel.select(z), z @ S.T)
    J = RNG.standard_normal((5, 2, S.shape[0]))
    np.testing.assert_allclose(sel.chain(J), J @ S, rtol=0, atol=1e-15)


def _fun(z):
    return np.stack([np.sin(z[:, 0]) * z[:, 1], np.exp(0.5 * z[:, 2]) + z[:, 0] ** 2], axis=1)


def _jac(z):
    J = np.zeros((z.shape[0], 2, 3))
    J[:, 0, 0], J[:, 0, 1] = np.cos(z[:, 0]) * z[:, 1], np.sin(z[:, 0])
    J[:, 1, 0], J[:, 1, 2] = 2 * z[:, 0], 0.5 * np.exp(0.5 * z[:, 2])
    return J


@pytest.mark.parametrize("scheme,tol", [("central", 1e-8), ("forward", 1e-5)])
def test_finite_differences_at_zero_inputs(scheme, tol):
    z = np.array([[0.0, 0.0, 0.0], [0.0, 1.3, -0.2], [0.7, 0.0, 0.0]])
    ev = FiniteDifferenceResidualModel(_fun, scheme=scheme).evaluate(z)
    assert np.all(np.isfinite(ev.jacobian))
    np.testing.assert_allclose(ev.jacobian, _jac(z), rtol=0, atol=tol)


@pytest.mark.parametrize("step", [np.inf, np.nan, 0.0, -1e-6])
def test_finite_difference_step_must_be_positive_finite(step):
    with pytest.raises(ValueError, match="step"):
        FiniteDifferenceResidualModel(_fun, step=step)
    with pytest.raises(ValueError, match="hessian_step"):
        FiniteDifferenceResidualModel(_fun, hessian_step=step)


def test_covariance_of_a_callable_without_one_is_a_type_error():
    model = CallableResidualModel(_fun, _jac, input_dim=3, output_dim=2)
    assert not model.provides_covariance
    with pytest.raises(TypeError, match="covariance"):
        model.evaluate(np.zeros((2, 3)), covariance=True)


def _square_reference(z):
    f = z @ S_SQUARE.T
    t = np.tanh(f @ W.T)
    return t, ((1 - t ** 2)[:, :, None] * W[None]) @ S_SQUARE


def test_jax_square_selector_applies_the_chain_rule():
    pytest.importorskip("jax")
    jnp = pytest.importorskip("jax.numpy")
    from l4acados.models import JAXResidualModel

    model = JAXResidualModel(lambda f: jnp.tanh(jnp.asarray(W) @ f),
                             feature_selector=FeatureSelector(S_SQUARE))
    z = RNG.standard_normal((4, 3))
    ev = model.evaluate(z)
    value, jac = _square_reference(z)
    np.testing.assert_allclose(ev.value, value, rtol=1e-13)
    np.testing.assert_allclose(ev.jacobian, jac, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize(("jacobian", "compile_"), [("batched", "eager"), ("rev", "eager"),
                                                   ("fwd", "eager"), ("rev", "trace"),
                                                   ("fwd", "trace")])
def test_pytorch_square_selector_applies_the_chain_rule(jacobian, compile_):
    torch = pytest.importorskip("torch")
    from l4acados.models import PyTorchResidualModel

    lin = torch.nn.Linear(3, 2, bias=False, dtype=torch.float64)
    with torch.no_grad():
        lin.weight.copy_(torch.tensor(W))
    model = PyTorchResidualModel(torch.nn.Sequential(lin, torch.nn.Tanh()),
                                 feature_selector=FeatureSelector(S_SQUARE), jacobian=jacobian,
                                 compile=compile_)
    z = RNG.standard_normal((4, 3))
    ev = model.evaluate(z)
    if compile_ == "trace":
        assert model.compile_fallback_reason is None  # the traced graph ran
    value, jac = _square_reference(z)
    np.testing.assert_allclose(ev.value, value, rtol=1e-12)
    np.testing.assert_allclose(ev.jacobian, jac, rtol=1e-11, atol=1e-13)


def test_chain_hessian_with_repeated_indices_adds_the_blocks():
    """A selection that repeats an input (``f = (z0, z0, z2)``): ``Sᵀ H S`` sums the
    entries of the repeated feature (a scatter would overwrite them)."""
    from l4acados.models._hessian import chain_hessian

    sel = FeatureSelector.from_indices([0, 0, 2], nz=4)
    L = RNG.standard_normal((5, 2, 3, 3))
    H = L + L.swapaxes(-1, -2)  # symmetric (N, ng, nf, nf)
    S = sel.matrix
    want = np.einsum("pa,...pq,qb->...ab", S, H, S)
    got = chain_hessian(sel, H)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-14)
    np.testing.assert_allclose(got[..., 0, 0], H[..., :2, :2].sum(axis=(-1, -2)), atol=1e-14)
