"""The fast path's input maps (feature selection and ``active_dims`` composed into one
slice, index list or matrix, :class:`~l4acados.models.gp._predict.InputMap`) against
GPyTorch's own posterior with an autograd Jacobian (the generic path), for every kernel
family, several sizes and every kind of selector."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("gpytorch")

import _gp_factories as F  # noqa: E402

from l4acados.models.features import FeatureSelector  # noqa: E402
from l4acados.models.gp._predict import InputMap  # noqa: E402
from l4acados.models.gpytorch import GPyTorchResidualModel  # noqa: E402

NZ = 6
SELECTORS = {
    "none": None,
    "block": FeatureSelector.from_indices([2, 3, 4], nz=NZ),  # a contiguous slice
    "permuted": FeatureSelector.from_indices([4, 0, 3], nz=NZ),  # index list
    "repeated": FeatureSelector.from_indices([1, 1, 5], nz=NZ),  # chain rule sums
    "matrix": FeatureSelector(np.array([[1.0, 0, 0.5, 0, 0, 0], [0, -1.0, 0, 0, 2.0, 0],
                                        [0.3, 0, 0, 1.0, 0, -0.7]])),
}


def _compare(fast: GPyTorchResidualModel, ref: GPyTorchResidualModel, z: np.ndarray,
             tol: float) -> None:
    a, b = fast.evaluate(z, covariance=True), ref.evaluate(z, covariance=True)
    assert fast.path == "fast" and ref.path == "generic"
    np.testing.assert_allclose(a.value, b.value, rtol=0, atol=tol)
    np.testing.assert_allclose(a.jacobian, b.jacobian, rtol=0, atol=tol)
    np.testing.assert_allclose(a.covariance, b.covariance, rtol=0, atol=tol)


@pytest.mark.parametrize("selector", list(SELECTORS))
@pytest.mark.parametrize("kernel", ["rbf", "matern12", "matern32", "matern52"])
@pytest.mark.parametrize("active", [None, [0, 2]])
def test_selectors_and_active_dims_match_gpytorch(selector, kernel, active):
    sel = SELECTORS[selector]
    nf = 3 if sel is not None else NZ
    model, lik = F.make_gp("multitask", kernel, n=40, nf=nf, ng=3, active_dims=active)
    fast = GPyTorchResidualModel(model, lik, feature_selector=sel, path="fast")
    ref = GPyTorchResidualModel(model, lik, feature_selector=sel, path="generic")
    z = np.random.default_rng(3).uniform(-1.5, 1.5, (11, NZ if sel is not None else nf))
    _compare(fast, ref, z, 1e-9)


@pytest.mark.parametrize("n, stages", [(1, 1), (7, 3), (250, 40)])
def test_sizes_match_gpytorch(n, stages):
    model, lik = F.make_gp("batch", "rbf", n=n, nf=4, ng=2)
    sel = FeatureSelector.from_indices([5, 1, 2, 0], nz=NZ)
    fast = GPyTorchResidualModel(model, lik, feature_selector=sel, path="fast")
    ref = GPyTorchResidualModel(model, lik, feature_selector=sel, path="generic")
    z = np.random.default_rng(n).uniform(-1.5, 1.5, (stages, NZ))
    _compare(fast, ref, z, 1e-9)
    # a second horizon length in between keeps both plans right
    _compare(fast, ref, z[:1], 1e-9)
    _compare(fast, ref, z, 1e-9)


def test_input_map_kinds():
    assert InputMap.compose(6, None, None, None).cols == slice(0, 6)
    s = SELECTORS["block"]
    assert InputMap.compose(6, s.matrix, s.indices, None).cols == slice(2, 5)
    assert InputMap.compose(6, s.matrix, s.indices, np.array([0, 2])).index.tolist() == [2, 4]
    s = SELECTORS["repeated"]
    assert InputMap.compose(6, s.matrix, s.indices, None).matrix.shape == (3, 6)
    s = SELECTORS["matrix"]
    m = InputMap.compose(6, s.matrix, s.indices, np.array([2])).matrix
    np.testing.assert_array_equal(m, s.matrix[[2]])
