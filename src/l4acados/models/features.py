r"""Feature selection: the residual model sees a linear map of the stage input.

Many residual models depend on a few of the inputs only (a GP on the velocities, a
network that ignores the position). A :class:`FeatureSelector` holds the matrix
:math:`S \in \mathbb{R}^{n_f \times n_z}` with

.. math:: f_k = S z_k, \qquad
   \frac{\partial g}{\partial z}(z_k) = \frac{\partial \tilde g}{\partial f}(f_k)\, S,

where :math:`\tilde g` is the learned model on the features, :math:`g = \tilde g \circ S`.

Shapes (``N`` stages):

- ``z``: ``(N, nz)`` (any leading shape works)
- ``features = select(z)``: ``(N, nf)``
- ``jac_features``: ``(N, ng, nf)``, ``chain(jac_features)``: ``(N, ng, nz)``

A pure selection (every row of :math:`S` a unit vector) is stored as ``indices`` and
applied by indexing, not by a matrix product. The class is numpy-only and framework
neutral: the PyTorch, GPyTorch and JAX models select on the host before the transfer
and apply the chain rule on the host after it.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import final

import numpy as np

from l4acados.errors import ResidualShapeError, ShapeError

__all__ = ["FeatureSelector"]


@final
class FeatureSelector:
    """The map :math:`z \\mapsto S z` from stage inputs to model features.

    ``FeatureSelector(input_selection, nz=None)`` reads ``input_selection`` as

    - a 2-D array: the matrix ``S`` of shape ``(nf, nz)``;
    - a 1-D boolean array, or a 1-D array of zeros and ones without ``nz``: a mask of
      length ``nz``, selecting the entries that are true (``[1, 0, 1]``: ``z0, z2``);
    - a 1-D integer array with ``nz``: the indices of the selected entries, in order.

    A 0-1 integer array of length ``nz`` together with ``nz`` could be either, and is
    refused: use :meth:`from_mask` or :meth:`from_indices` to say which.
    """

    def __init__(self, input_selection: Sequence | np.ndarray, nz: int | None = None):
        arr = np.asarray(input_selection)
        nz = None if nz is None else _checked_nz(nz)
        if arr.ndim == 2:
            self._init_matrix(arr, nz)
        elif arr.ndim == 1 and arr.dtype == np.bool_:
            self._init_mask(arr, nz)
        elif arr.ndim == 1 and arr.size > 0 and arr.dtype.kind in "iu":
            is_01 = bool(np.all((arr == 0) | (arr == 1)))
            if nz is None:
                if not is_01:
                    raise ValueError(f"input_selection {arr.tolist()}: integer indices need "
                                     "nz; without nz expected a 0-1 mask")
                self._init_mask(arr, None)
            elif is_01 and arr.size == nz:
                raise ValueError(f"input_selection {arr.tolist()} with nz={nz} is ambiguous "
                                 "(0-1 mask or indices): use FeatureSelector.from_mask or "
                                 "FeatureSelector.from_indices")
            else:
                self._init_indices(arr, nz)
        else:
            raise ShapeError("input_selection: expected a 1-D mask or index list or a 2-D "
                             f"matrix (nf, nz), got shape {arr.shape} and dtype {arr.dtype}")

    @classmethod
    def from_mask(cls, mask: Sequence | np.ndarray) -> FeatureSelector:
        """Select ``z[..., mask]``; ``mask`` is boolean or 0-1 of length ``nz``."""
        arr = np.asarray(mask)
        if arr.ndim != 1 or arr.dtype.kind not in "biu" or not np.all((arr == 0) | (arr == 1)):
            raise ValueError(f"mask: expected a 1-D boolean or 0-1 array, got {arr!r}")
        self = cls.__new__(cls)
        self._init_mask(arr.astype(bool), None)
        return self

    @classmethod
    def from_indices(cls, indices: Sequence[int] | np.ndarray, nz: int) -> FeatureSelector:
        """Select ``z[..., indices]`` out of ``nz`` inputs (repeats allowed)."""
        arr = np.asarray(indices)
        if arr.ndim != 1 or arr.size == 0 or arr.dtype.kind not in "iu":
            raise ValueError(f"indices: expected a non-empty 1-D integer array, got {arr!r}")
        self = cls.__new__(cls)
        self._init_indices(arr, _checked_nz(nz))
        return self

    @classmethod
    def from_matrix(cls, matrix: Sequence | np.ndarray) -> FeatureSelector:
        """Use the linear map ``features = z @ matrix.T``; ``matrix``: ``(nf, nz)``."""
        arr = np.asarray(matrix)
        if arr.ndim != 2:
            raise ShapeError(f"matrix: expected shape (nf, nz), got {arr.shape}")
        return cls(arr)

    # --- construction helpers -------------------------------------------------------------

    def _init_mask(self, mask: np.ndarray, nz: int | None) -> None:
        if nz is not None and mask.size != nz:
            raise ShapeError(f"mask: expected length nz={nz}, got {mask.size}")
        if not np.any(mask):
            raise ValueError("mask selects no input: expected at least one true entry")
        self._set_indices(np.flatnonzero(mask), mask.size)

    def _init_indices(self, indices: np.ndarray, nz: int) -> None:
        if np.any(indices < 0) or np.any(indices >= nz):
            raise ValueError(f"indices: expected values in [0, {nz}), got {indices.tolist()}")
        self._set_indices(indices, nz)

    def _init_matrix(self, matrix: np.ndarray, nz: int | None) -> None:
        if matrix.dtype.kind not in "biuf":
            raise ShapeError(f"matrix: expected a real array, got dtype {matrix.dtype}")
        if matrix.shape[0] == 0 or matrix.shape[1] == 0:
            raise ShapeError(f"matrix: expected shape (nf, nz) with nf, nz >= 1, "
                             f"got {matrix.shape}")
        if nz is not None and matrix.shape[1] != nz:
            raise ShapeError(f"matrix: expected {nz} columns (nz), got shape {matrix.shape}")
        m = np.array(matrix, dtype=np.float64)
        if not np.all(np.isfinite(m)):
            raise ValueError("matrix: expected finite entries")
        unit_rows = np.all((m == 0) | (m == 1), axis=1) & (np.count_nonzero(m, axis=1) == 1)
        if np.all(unit_rows):
            self._set_indices(np.argmax(m, axis=1), m.shape[1])
        else:
            self._indices = None
            self._unique = False
            self._matrix = m
            self._matrix.setflags(write=False)

    def _set_indices(self, indices: np.ndarray, nz: int) -> None:
        self._indices = np.array(indices, dtype=np.intp)
        self._indices.setflags(write=False)
        self._unique = np.unique(self._indices).size == self._indices.size
        self._matrix = np.eye(nz)[self._indices]
        self._matrix.setflags(write=False)

    # --- public API -----------------------------------------------------------------------

    @property
    def matrix(self) -> np.ndarray:
        """``S``, float64 of shape ``(nf, nz)`` (read-only)."""
        return self._matrix

    @property
    def indices(self) -> np.ndarray | None:
        """The selected input indices ``(nf,)`` for a pure selection, else ``None``."""
        return self._indices

    @property
    def nz(self) -> int:
        """Number of stage inputs ``nz``."""
        return self._matrix.shape[1]

    @property
    def nf(self) -> int:
        """Number of features ``nf``."""
        return self._matrix.shape[0]

    def select(self, z: np.ndarray) -> np.ndarray:
        """Features ``S z`` row-wise: ``(..., nz) -> (..., nf)``, float64."""
        z = np.asarray(z, dtype=np.float64)
        if z.ndim == 0 or z.shape[-1] != self.nz:
            raise ResidualShapeError(f"feature selector input: expected shape (..., {self.nz}), "
                                     f"got {z.shape}")
        if self._indices is not None:
            return z[..., self._indices]
        return z @ self._matrix.T

    def chain(self, jac_features: np.ndarray) -> np.ndarray:
        """Chain rule ``J_f S``: ``(..., ng, nf) -> (..., ng, nz)``, float64."""
        jac = np.asarray(jac_features, dtype=np.float64)
        if jac.ndim < 2 or jac.shape[-1] != self.nf:
            raise ResidualShapeError(f"feature Jacobian: expected shape (..., ng, {self.nf}), "
                                     f"got {jac.shape}")
        if self._indices is not None and self._unique:
            out = np.zeros(jac.shape[:-1] + (self.nz,))
            out[..., self._indices] = jac
            return out
        return jac @ self._matrix

    def __repr__(self) -> str:
        if self._indices is not None:
            return f"FeatureSelector(indices={self._indices.tolist()}, nz={self.nz})"
        return f"FeatureSelector(matrix of shape {self._matrix.shape})"


def _checked_nz(nz: object) -> int:
    if isinstance(nz, bool) or not isinstance(nz, int | np.integer) or nz < 1:
        raise ValueError(f"nz must be a positive integer, got {nz!r}")
    return int(nz)
