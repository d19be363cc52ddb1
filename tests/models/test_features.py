"""FeatureSelector: construction, selection and the chain rule ``J_z = J_f S``."""

from __future__ import annotations

import numpy as np
import pytest

from l4acados.errors import ResidualShapeError, ShapeError
from l4acados.models.features import FeatureSelector


@pytest.mark.parametrize("selection", [[True, False, True, False], [1, 0, 1, 0],
                                       np.array([1, 0, 1, 0], dtype=np.uint8)])
def test_mask(selection):
    s = FeatureSelector(selection)
    assert (s.nz, s.nf) == (4, 2) and s.indices.tolist() == [0, 2]
    np.testing.assert_array_equal(s.matrix, np.eye(4)[[0, 2]])


def test_indices_and_equivalent_constructors():
    s = FeatureSelector([3, 1], nz=5)
    assert (s.nz, s.nf) == (5, 2) and s.indices.tolist() == [3, 1]
    assert FeatureSelector.from_indices([3, 1], 5).indices.tolist() == [3, 1]
    assert FeatureSelector.from_indices([1, 0], 2).indices.tolist() == [1, 0]
    assert FeatureSelector.from_mask([0, 1]).indices.tolist() == [1]
    assert FeatureSelector([True, True], nz=2).indices.tolist() == [0, 1]


def test_unit_row_matrix_becomes_indices_and_general_matrix_stays():
    assert FeatureSelector(np.eye(3)[[2, 0]]).indices.tolist() == [2, 0]
    m = np.array([[1.0, 2.0, 0.0]])
    s = FeatureSelector.from_matrix(m)
    assert s.indices is None and (s.nf, s.nz) == (1, 3)
    np.testing.assert_array_equal(s.matrix, m)
    with pytest.raises(ValueError, match="read-only"):
        s.matrix[0, 0] = 5.0


@pytest.mark.parametrize("selection", [[True, False, True], [2, 0, 2], [[1.0, 0.5, 0.0],
                                                                        [0.0, 1.0, -1.0]]])
def test_select_and_chain_agree_with_matrix_algebra(selection):
    s = FeatureSelector(selection, nz=3) if np.asarray(selection).dtype.kind == "i" \
        else FeatureSelector(selection)
    rng = np.random.default_rng(0)
    z = rng.standard_normal((4, 3))
    np.testing.assert_allclose(s.select(z), z @ s.matrix.T, rtol=1e-15)
    jac_f = rng.standard_normal((4, 2, s.nf))
    np.testing.assert_allclose(s.chain(jac_f), jac_f @ s.matrix, rtol=1e-15, atol=1e-15)
    assert s.chain(jac_f).shape == (4, 2, 3)


def test_pure_selection_uses_indexing_not_the_matrix(monkeypatch):
    s = FeatureSelector([0, 2, 1], nz=4)
    monkeypatch.setattr(s, "_matrix", np.full((3, 4), np.nan))  # a matmul would give NaN
    z = np.arange(8.0).reshape(2, 4)
    np.testing.assert_array_equal(s.select(z), z[:, [0, 2, 1]])
    np.testing.assert_array_equal(s.chain(np.ones((2, 1, 3)))[:, 0], [[1, 1, 1, 0]] * 2)


@pytest.mark.parametrize(("args", "error", "match"), [
    (([1, 0, 1], 3), ValueError, "ambiguous"),
    (([0, 3],), ValueError, "need nz"),
    (([0, 3], 3), ValueError, r"values in \[0, 3\)"),
    (([-1], 3), ValueError, r"values in \[0, 3\)"),
    (([False, False],), ValueError, "selects no input"),
    (([True, False], 3), ShapeError, "length nz=3"),
    ((np.ones((2, 3)), 4), ShapeError, "4 columns"),
    ((np.zeros((1, 2, 3)),), ShapeError, "got shape"),
    (([0.5, 1.0],), ShapeError, "1-D mask or index list"),
    (([0, 1], 0), ValueError, "positive integer"),
    (([[np.nan, 1.0]],), ValueError, "finite"),
])
def test_bad_construction(args, error, match):
    with pytest.raises(error, match=match):
        FeatureSelector(*args)


def test_wrong_widths():
    s = FeatureSelector([0, 1], nz=3)
    with pytest.raises(ResidualShapeError, match=r"expected shape \(\.\.\., 3\), got \(2, 2\)"):
        s.select(np.zeros((2, 2)))
    with pytest.raises(ResidualShapeError, match=r"\(\.\.\., ng, 2\), got \(2, 1, 3\)"):
        s.chain(np.zeros((2, 1, 3)))
