r"""Zero-order GP-MPC for many instances of one OCP: one GP call with covariance for all.

Every SQP iteration of the batch calls the residual model **once** on all instances and
stages, ``Z: (n_batch·N, nz)`` -> mean, Jacobian and covariance
``Σ^d (n_batch·N, nd, nd)``; then every instance :math:`i` propagates its covariances
:math:`\Sigma^i_k` and tightens its constraints by :math:`\beta^i` as the single
:mod:`~l4acados.controllers.zero_order_gpmpc` does (the formulas there). Each instance has
its own initial covariance :math:`P^i_0` and nominal bounds; process noise, feedback gain
and :math:`\gamma` are common. Instance ``i`` follows exactly the iterates of its own
``ZeroOrderGPMPC`` on the same data. The propagation is the hook
:class:`~l4acados.controllers.uncertainty_hook.UncertaintyHook` (C or numpy backend) on a
:class:`~l4acados.controllers.batch_residual_learning_mpc.BatchResidualLearningMPC`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from l4acados.controllers.batch_residual_learning_mpc import (
    BatchPreparationHook,
    BatchResidualLearningMPC,
    check_index,
    choose_backend,
)
from l4acados.controllers.zero_order_gpmpc import (
    CovarianceUpdate,
    ZoroFront,
    backend_property,
    zoro_setup,
)
from l4acados.models.base import ResidualModel
from l4acados.terms import Term
from l4acados.transform import Linearization

__all__ = ["BatchZeroOrderGPMPC"]


class BatchZeroOrderGPMPC(ZoroFront, BatchResidualLearningMPC):
    """``n_batch`` instances of :class:`ZeroOrderGPMPC` with one model call.

    Parameters are those of :class:`ZeroOrderGPMPC` (``uncertainty_backend`` is its
    ``backend``: ``"c"`` or ``"numpy"``) plus ``n_batch``, ``num_threads`` and ``backend``
    (see :class:`BatchResidualLearningMPC`). Attributes: those of
    :class:`BatchResidualLearningMPC` (``batch`` is the controller itself),
    ``tightening``, ``settings`` (per instance, a list). Unconverged QPs are counted per
    instance as there (``get_stats("qp_unconverged")``, :attr:`qp_unconverged_total`).
    """

    def __init__(self, ocp, n_batch: int, B: np.ndarray | None = None,
                 residual_model: ResidualModel | None = None, *,
                 probability: float | Mapping[str, float | Sequence[float]] | None = None,
                 backoff_scaling_gamma: float | None = None,
                 covariance_update: CovarianceUpdate = "zero-order",
                 use_residual_covariance: bool = True,
                 linearization: Linearization = "embedded", num_threads: int = 1,
                 use_cython: bool | None = None, cache_dir=None, backend: str = "auto",
                 zoro_description: Any = None, uncertainty_backend: str = "c",
                 hooks: Sequence[BatchPreparationHook] = (), terms: Sequence[Term] = ()):
        choose_backend(backend, n_batch)  # checks n_batch and backend first
        inner, Bd, sources, self._hook = zoro_setup(
            ocp, B, residual_model, probability=probability,
            backoff_scaling_gamma=backoff_scaling_gamma, covariance_update=covariance_update,
            use_residual_covariance=use_residual_covariance, zoro_description=zoro_description,
            n=int(n_batch), backend=uncertainty_backend, terms=terms)
        super().__init__(inner, int(n_batch), Bd, residual_model, linearization=linearization,
                         num_threads=num_threads, use_cython=use_cython, cache_dir=cache_dir,
                         backend=backend, hooks=(self._hook, *hooks), extra_files=sources,
                         terms=terms)
        self._attach()

    batch = property(lambda self: self, doc="the controller itself (formerly an inner one)")
    settings = property(lambda self: self._hook.settings, doc="per instance settings")

    def set(self, i: int, stage: int, field_: str, value) -> None:
        """As :meth:`BatchResidualLearningMPC.set`; tightened bound fields set the instance's
        nominal bounds (tightened at its next update)."""
        v = self._hook.record_nominal(check_index(i, self.n_batch), stage, field_, value)
        if v is None:
            super().set(i, stage, field_, value)
        else:
            super().constraints_set(i, stage, field_, v)

    constraints_set = set

    def set_all(self, stage: int, field_: str, values) -> None:
        """As :meth:`BatchResidualLearningMPC.set_all`; the rows of a tightened bound field
        set the instances' nominal bounds (tightened at their next update)."""
        if self.tightening.key_at(stage, field_) is None:
            super().set_all(stage, field_, values)
            return
        v = self.check_batch(values, self._be.width(stage, field_), f"{field_} at stage {stage}")
        for i in range(self.n_batch):
            self.set(i, stage, field_, v[i])

    uncertainty_backend = backend_property("uncertainty_backend")

    # ------------------------------------------------------------ uncertainty settings
    def set_initial_covariance(self, i: int, P0: np.ndarray) -> None:
        """:math:`\\Sigma^i_0` ``(nx, nx)`` of instance ``i``."""
        self._hook.set_initial_covariance(check_index(i, self.n_batch), P0)

    # ------------------------------------------------------------ results
    def get_covariances(self, i: int) -> np.ndarray:
        """:math:`\\Sigma^i_0..\\Sigma^i_N` ``(N+1, nx, nx)`` of instance ``i``'s last update."""
        return self._hook.covariances(check_index(i, self.n_batch))

    def get_backoffs(self, i: int) -> dict[str, np.ndarray]:
        """Back-offs of instance ``i``, as :meth:`ZeroOrderGPMPC.get_backoffs`."""
        return self._hook.backoffs(check_index(i, self.n_batch))

    def get_tightened_bounds(self, i: int) -> dict[str, np.ndarray]:
        """Bound vectors of instance ``i``'s last update, as
        :meth:`ZeroOrderGPMPC.get_tightened_bounds`."""
        return self._hook.tightened_bounds(check_index(i, self.n_batch))
