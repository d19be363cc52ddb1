r"""Terms: what is computed outside acados and enters its OCP as stage parameters.

A term owns parameter blocks appended after the user's parameters ``p``, the model inputs
of the rows it covers, and the packing of its linearization into those blocks. The engine
runs every SQP iteration as (for the ``n`` active instances)

1. read ``X (n, N+1, nx)``, ``U (n, N, nu)``;
2. per distinct model: stack the ``inputs`` of its terms, **one**
   ``model.evaluate(rows, jacobian=True, covariance=...)``, split the result by rows;
3. ``term.pack(P, X, U, inputs, evaluation)`` for every term, ``P (n, N+1, np_total)``;
4. write ``P``, acados' preparation, the hooks, the QP.

Learned terms are affine in their input :math:`z` at the linearization point :math:`\hat z`,
:math:`\ell(z) \approx \hat\ell + \hat L (z - \hat z)`, so the QP acados builds has the value
and the Jacobian of the same function written in CasADi.

Nothing here touches acados or the disk.
"""

from __future__ import annotations

import abc
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

from l4acados.models.base import ResidualEvaluation, ResidualModel

__all__ = ["ParameterBuilder", "StageLayout", "Term"]


@dataclass(frozen=True)
class StageLayout:
    """Offsets of every parameter block in a stage's parameter vector ``p (np_total,)``."""

    np_user: int
    np_total: int
    blocks: dict[str, slice] = field(default_factory=dict)

    @property
    def user(self) -> slice:
        return slice(0, self.np_user)

    def __getitem__(self, name: str) -> slice:
        try:
            return self.blocks[name]
        except KeyError:
            raise KeyError(f"no parameter block {name!r}; blocks: {sorted(self.blocks)}") from None


class ParameterBuilder:
    """Build-time allocator of parameter blocks after the user's ``np_user`` parameters.

    ``add(name, size)`` returns a CasADi symbol ``(size, 1)`` of the class of ``like`` (SX
    or MX, as ``ocp.model.x``); :meth:`layout` gives the finished :class:`StageLayout` and
    :meth:`symbols` the blocks in order (to be appended to the user's ``p``).
    """

    def __init__(self, like: Any, np_user: int):
        self._cls = ca.MX if isinstance(like, ca.MX) else ca.SX
        self.np_user = int(np_user)
        self._off = self.np_user
        self._blocks: dict[str, slice] = {}
        self._syms: list[Any] = []

    def add(self, name: str, size: int) -> Any:
        if name in self._blocks:
            raise ValueError(f"parameter block {name!r} allocated twice: expected unique names")
        if int(size) < 0:
            raise ValueError(f"parameter block {name!r}: expected size >= 0, got {size}")
        self._blocks[name] = slice(self._off, self._off + int(size))
        self._off += int(size)
        s = self._cls.sym(f"l4a_{name}", int(size))
        self._syms.append(s)
        return s

    def symbols(self) -> list[Any]:
        return list(self._syms)

    def layout(self) -> StageLayout:
        return StageLayout(self.np_user, self._off, dict(self._blocks))


class Term(abc.ABC):
    """Something computed outside acados whose linearization enters as stage parameters.

    Attributes: ``model`` (a :class:`ResidualModel` the engine evaluates, or ``None``; a
    model object shared by several terms is called once on all their rows) and ``stages``
    (the stages ``0..N`` whose parameters the term writes).
    """

    model: ResidualModel | None = None
    stages: tuple[int, ...] = ()

    def needs_covariance(self) -> bool:
        """Whether the engine asks the model for its predictive covariance."""
        return False

    @abc.abstractmethod
    def transform(self, ocp: Any, builder: ParameterBuilder) -> None:
        """Build time: modify the (already copied) OCP's expressions, allocating the
        term's parameter blocks through ``builder``; typed errors on bad input."""

    def bind(self, layout: StageLayout) -> None:
        """After every term transformed: take the term's slices from ``layout``."""
        return None

    def inputs(self, X: np.ndarray, U: np.ndarray) -> np.ndarray | None:
        """Model inputs ``(M, d)`` of the rows this term covers, instance-major (row
        ``i·len(stages) + j`` for stage ``stages[j]`` of instance ``i``), from
        ``X (n, N+1, nx)`` and ``U (n, N, nu)``; ``None`` for a term without a model."""
        return None

    @abc.abstractmethod
    def pack(self, P: np.ndarray, X: np.ndarray, U: np.ndarray, inputs: np.ndarray | None,
             evaluation: ResidualEvaluation | None) -> None:
        """Write the term's blocks into ``P (n, N+1, np_total)`` in place, from the model's
        ``evaluation`` of ``inputs`` (value ``(M, m)``, jacobian ``(M, m, d)``)."""


def split_rows(counts: Sequence[int]) -> list[slice]:
    """Consecutive row slices of the given sizes (to split one stacked evaluation)."""
    out, o = [], 0
    for c in counts:
        out.append(slice(o, o + int(c)))
        o += int(c)
    return out
