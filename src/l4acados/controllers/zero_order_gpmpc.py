r"""Zero-order GP-MPC: residual-learning MPC with covariance propagation and tightening.

Dynamics :math:`x_{k+1} = F(x_k, u_k) + B_d\, g(x_k, u_k) + G w_k` with a residual model
whose prediction is Gaussian, :math:`g \sim \mathcal N(\mu^d, \Sigma^d)`, and
:math:`w_k \sim \mathcal N(0, \Sigma_w)`. Between the linearization (acados' preparation
phase) and the QP of every SQP iteration the state covariances along the current iterate
are propagated (paper, Eq. 5, with an ancillary feedback :math:`u = \hat u + K (x - \hat x)`:
:math:`A + BK`, acados' zoRO template uses :math:`A - BK`),

.. math::
   \Sigma_0 = P_0,\qquad
   \Sigma_{k+1} = (A_k + B_k K)\,\Sigma_k\,(A_k + B_k K)^\top
                  + B_d\,\Sigma^d(\hat z_k)\,B_d^\top + G \Sigma_w G^\top,

with :math:`A_k, B_k` the QP's dynamics Jacobians (nominal plus :math:`B_d \hat G`) and
:math:`\Sigma^d(\hat z_k)` ``(N, nd, nd)`` from the same batched residual call that gives the
mean and Jacobian, and each selected constraint is tightened by (Eq. 6)

.. math:: \beta_j = \gamma_j \sqrt{(C_j + D_j K)\,\Sigma_k\,(C_j + D_j K)^\top
          + \sigma^2_{\ell,j}(\hat z_k)},\qquad \gamma_j = \Phi^{-1}(p_j),

:math:`\sigma^2_{\ell,j}` the predictive variance of a learned constraint row
(:class:`~l4acados.learned.LearnedConstraint` with ``tighten=``; zero for every other row).
The numbers come from acados' ``ZoroDescription`` on the nominal OCP (the docs' zero-order
GP-MPC page has the table); the propagation is the preparation hook
:class:`~l4acados.controllers.uncertainty_hook.UncertaintyHook`.
``covariance_update="fixed"`` (cautious GP-MPC, Table I of the paper) propagates once per
:meth:`ZeroOrderGPMPC.solve`, at the initial iterate; ``"zero-order"`` at every SQP
iteration. :meth:`~ZeroOrderGPMPC.get_covariances` ``(N+1, nx, nx)`` and
:meth:`~ZeroOrderGPMPC.get_backoffs` return what the last update used.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, Literal

import numpy as np

from l4acados._acados import acados_template
from l4acados.controllers.engine import check_B, check_choice, check_model
from l4acados.controllers.residual_learning_mpc import PreparationHook, ResidualLearningMPC
from l4acados.controllers.uncertainty_hook import UncertaintyHook
from l4acados.errors import PropagationError
from l4acados.learned import LearnedConstraint
from l4acados.models.base import ResidualModel
from l4acados.terms import Term
from l4acados.transform import Linearization
from l4acados.uncertainty.custom_update import render_custom_update, with_custom_update
from l4acados.uncertainty.tightening import (
    LearnedRows,
    ZoroDescriptionError,
    check_matrix,
    noise_matrix,
    updated_gammas,
    zoro_description_of,
    zoro_tightening,
)

__all__ = ["PropagationError", "ZeroOrderGPMPC", "zoro_setup"]

CovarianceUpdate = Literal["zero-order", "fixed"]
Backend = Literal["c", "numpy"]


def zoro_setup(ocp, B, residual_model, *, probability, backoff_scaling_gamma,
               covariance_update: str, use_residual_covariance: bool, zoro_description: Any,
               n: int, backend: str, terms: Sequence[Term] = ()
               ) -> tuple[Any, np.ndarray | None, Any, UncertaintyHook]:
    """Check the arguments of the zoGPMPC fronts; return the inner OCP (with the compiled
    update as custom update), ``B_d``, the update's sources (a function of the OCP the
    terms transformed: the tightening is laid out on it, learned constraint rows included)
    and the hook for ``n`` instances."""
    at = acados_template()
    if not isinstance(ocp, at.AcadosOcp):
        raise TypeError(f"ocp: expected an acados_template.AcadosOcp, got {type(ocp).__name__}")
    check_choice("covariance_update", covariance_update, ("zero-order", "fixed"))
    if not isinstance(use_residual_covariance, (bool, np.bool_)):
        raise TypeError(f"use_residual_covariance: expected a bool, got "
                        f"{use_residual_covariance!r}")
    check_choice("backend", backend, ("c", "numpy"))
    desc = zoro_description_of(ocp, zoro_description)
    if ocp.model.x is None or ocp.model.u is None:
        raise ZoroDescriptionError("ocp.model.x and ocp.model.u must be set")
    check_model(residual_model)
    Bd = check_B(B, int(ocp.model.x.shape[0]), residual_model, "nd")
    Bd_cov = Bd if use_residual_covariance and residual_model is not None else None
    if Bd_cov is not None and residual_model.provides_covariance is False:
        raise PropagationError(f"residual_model: {type(residual_model).__name__} gives no "
                               "predictive covariance Σ^d to propagate: expected a model with "
                               "one (e.g. GPyTorchResidualModel), or use_residual_covariance="
                               "False")
    learned = [t for t in terms if isinstance(t, LearnedConstraint) and t.tightens]
    hook = UncertaintyHook(n, covariance_update, backend, learned)

    def sources(transformed) -> dict[str, str]:
        rows = [LearnedRows(terminal=t.stage == "terminal",
                            rows=tuple(r for r, _ in t.tightened_rows),
                            outputs=tuple(o for _, o in t.tightened_rows),
                            stages=t.stages, m=t.m) for t in learned]
        hook.set_layout(*zoro_tightening(transformed, desc, Bd_cov, rows,
                                         probability=probability,
                                         backoff_scaling_gamma=backoff_scaling_gamma))
        return render_custom_update(hook.tightening)

    return with_custom_update(ocp), Bd, sources, hook


def backend_property(name: str) -> property:
    """The property ``name`` of a zoGPMPC front: its hook's backend, ``"c"`` or ``"numpy"``."""

    def set_(self, value: str) -> None:
        self._hook.backend = check_choice(name, value, ("c", "numpy"))

    return property(lambda self: self._hook.backend, set_,
                    doc='``"c"`` or ``"numpy"``; may be switched between solves.')


class ZoroFront:
    """What the two zoGPMPC fronts share: the hook (``self._hook``, an
    :class:`UncertaintyHook`) run before every solve, the nominal bounds and the settings
    common to every instance."""

    _hook: UncertaintyHook
    nx: int
    nu: int
    covariance_updates = property(lambda self: self._hook.updates,
                                  doc="number of propagations run so far")

    @property
    def covariance_update(self) -> str:
        """``"zero-order"`` or ``"fixed"``."""
        return self._hook.covariance_update

    @covariance_update.setter
    def covariance_update(self, value: str) -> None:
        self._hook.covariance_update = check_choice("covariance_update", value,
                                                    ("zero-order", "fixed"))

    def preparation(self) -> None:
        """Residual call (with covariance), acados preparation, covariance propagation and
        tightening."""
        self._hook.new_solve()
        super().preparation()

    def solve(self, *, raise_on_failure: bool = True):
        """One SQP-RTI iteration, or SQP iterations to convergence (as the OCP says)."""
        self._hook.new_solve()
        return super().solve(raise_on_failure=raise_on_failure)

    def _attach(self) -> None:
        """After the build: the layout, and the solvers handed to the hook."""
        self.tightening = self._hook.tightening
        self._hook.attach(self.solvers)

    # ------------------------------------------------------------ uncertainty settings
    def set_feedback_gain(self, K: np.ndarray | None) -> None:
        """Ancillary feedback ``K`` ``(nu, nx)`` (``u = û + K (x − x̂)``) of every instance;
        ``None``: zero."""
        K = np.zeros((self.nu, self.nx)) if K is None else check_matrix(
            K, (self.nu, self.nx), "K")
        self._hook.set_common(K=K)

    def set_process_noise(self, W: np.ndarray, G: np.ndarray | None = None) -> None:
        """Process-noise covariance :math:`\\Sigma_w` ``(nw, nw)`` and its map ``G``
        ``(nx, nw)`` (``None``: identity) of every instance."""
        self._hook.set_common(W=noise_matrix(W, G, self.nx))

    def set_backoff_scaling(self, gamma: float | None = None, *, probability=None) -> None:
        """New :math:`\\gamma_j` of every instance: a common ``gamma`` for all fields and/or
        ``probability`` (as in the constructor); fields named in neither keep their values."""
        new = updated_gammas(self.tightening, self._hook.settings[0].gamma, gamma, probability)
        if new is not None:
            self._hook.set_common(gamma=new)


class ZeroOrderGPMPC(ZoroFront, ResidualLearningMPC):
    """Zero-order GP-MPC: a :class:`ResidualLearningMPC` whose preparation hook propagates
    covariances and tightens the constraints (see module docstring).

    Parameters
    ----------
    ocp:
        Nominal ``AcadosOcp`` carrying ``ocp.zoro_description`` (an acados
        ``ZoroDescription``, or the dict ``process_zoro_description`` returns); it is not
        modified.
    B:
        ``(nx, nd)`` map :math:`B_d` of the residual onto the state (default identity).
    residual_model:
        A :class:`ResidualModel` whose ``evaluate(..., covariance=True)`` gives
        :math:`\\Sigma^d` ``(N, nd, nd)``; ``None``: nominal model with process noise only.
    probability:
        Satisfaction probabilities :math:`p_j` (:math:`\\gamma_j = \\Phi^{-1}(p_j)`): one
        number for all tightened constraints, or a mapping field -> number or one value
        per entry of the field's index list, e.g. ``{"ubx": 0.95, "lh": [0.9, 0.99]}``.
    backoff_scaling_gamma:
        Common :math:`\\gamma` for all constraints not given in ``probability`` (default:
        the description's ``backoff_scaling_gamma``).
    covariance_update:
        ``"zero-order"`` (every SQP iteration) or ``"fixed"`` (once per solve).
    backend:
        ``"c"`` (compiled custom update, default) or ``"numpy"`` (reference). Both run on
        the same compiled solver; the attribute ``backend`` may be switched between solves.
    use_residual_covariance:
        ``False`` drops the :math:`B_d \\Sigma^d B_d^\\top` term (no covariance is requested
        from the model), e.g. for models without predictive covariance.
    linearization, use_cython, cache_dir, hooks, terms:
        As for :class:`ResidualLearningMPC`; ``hooks`` run after the tightening.
    zoro_description:
        Overrides ``ocp.zoro_description``.

    Attributes: those of :class:`ResidualLearningMPC` (``mpc`` is the controller itself,
    for code written against the earlier inner controller), ``tightening`` (the
    :class:`~l4acados.uncertainty.tightening.TighteningLayout`: fields, stages, indices),
    ``settings`` (the current ``K``, ``G Σ_w Gᵀ``, ``B_d``, ``P0``, ``γ`` and nominal
    bounds). Change the numbers with :meth:`set_initial_covariance`, :meth:`set_process_noise`,
    :meth:`set_feedback_gain`, :meth:`set_backoff_scaling` and nominal bounds with
    :meth:`constraints_set`; none of them recompiles. Unconverged QPs are counted as
    there (``get_stats("qp_unconverged")``, :attr:`qp_unconverged_total`).
    """

    def __init__(self, ocp, B: np.ndarray | None = None,
                 residual_model: ResidualModel | None = None, *,
                 probability: float | Mapping[str, float | Sequence[float]] | None = None,
                 backoff_scaling_gamma: float | None = None,
                 covariance_update: CovarianceUpdate = "zero-order", backend: Backend = "c",
                 use_residual_covariance: bool = True,
                 linearization: Linearization = "embedded", use_cython: bool | None = None,
                 cache_dir=None, hooks: Sequence[PreparationHook] = (),
                 zoro_description: Any = None, terms: Sequence[Term] = ()):
        inner, Bd, sources, self._hook = zoro_setup(
            ocp, B, residual_model, probability=probability,
            backoff_scaling_gamma=backoff_scaling_gamma, covariance_update=covariance_update,
            use_residual_covariance=use_residual_covariance, zoro_description=zoro_description,
            n=1, backend=backend, terms=terms)
        super().__init__(inner, Bd, residual_model, linearization=linearization,
                         use_cython=use_cython, cache_dir=cache_dir,
                         hooks=(self._hook, *hooks), extra_files=sources,
                         terms=terms)
        self._attach()

    mpc = property(lambda self: self, doc="the controller itself (formerly an inner one)")
    settings = property(lambda self: self._hook.settings[0],
                        doc="the uncertainty settings (K, W, B_d, P0, gamma, nominal bounds)")

    backend = backend_property("backend")

    def set(self, stage: int, field_: str, value) -> None:
        """Like ``AcadosOcpSolver.set``; bounds of tightened fields become the new nominal
        bounds (tightened again at the next update)."""
        v = self._hook.record_nominal(0, stage, field_, value)
        if v is None:
            super().set(stage, field_, value)
        else:
            super().constraints_set(stage, field_, v)

    def constraints_set(self, stage: int, field_: str, value) -> None:
        """Like ``AcadosOcpSolver.constraints_set``; for tightened fields ``value`` is the
        *nominal* bound vector (tightened at the next update)."""
        v = self._hook.record_nominal(0, stage, field_, value)
        super().constraints_set(stage, field_, value if v is None else v)

    # ------------------------------------------------------------ uncertainty settings
    def set_initial_covariance(self, P0: np.ndarray) -> None:
        """:math:`\\Sigma_0` ``(nx, nx)`` for the next updates (e.g. from an estimator)."""
        self._hook.set_initial_covariance(0, P0)

    # ------------------------------------------------------------ results
    def get_covariances(self) -> np.ndarray:
        """Predicted state covariances :math:`\\Sigma_0..\\Sigma_N` ``(N+1, nx, nx)`` of the
        last update (with the C backend as written back by the C code)."""
        return self._hook.covariances(0)

    def get_backoffs(self) -> dict[str, np.ndarray]:
        """Back-offs :math:`\\beta_j` of the last update per tightened field.

        Path fields (``"lbx"``, ``"ubu"``, ``"lh"``, ...): ``(N+1, n)`` indexed by stage, NaN
        where the field is not tightened (stage 0 for states and constraints, stage N);
        terminal fields (``"lbx_e"``, ...): ``(n,)``. Columns follow ``idx_<field>_t``.
        """
        return self._hook.backoffs(0)

    def get_tightened_bounds(self) -> dict[str, np.ndarray]:
        """The bound vectors set by the last update: like :meth:`get_backoffs` but the full
        vectors ``(N+1, size)`` (terminal: ``(size,)``), nominal where not tightened."""
        return self._hook.tightened_bounds(0)
