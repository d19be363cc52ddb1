r"""Residual-learning MPC: acados SQP / SQP-RTI with an external residual model.

Dynamics :math:`x_{k+1} = F(x_k, u_k) + B_d\, g(x_k, u_k)` with :math:`F` the nominal
discretized model of an ordinary ``AcadosOcp`` and :math:`g` a :class:`ResidualModel`.
Every SQP iteration (paper, Fig. 1):

1. *preparation*: read the iterate :math:`\hat z_k = [\hat x_k, \hat u_k]`,
   ``Z: (N, nz)``; call the residual model **once** for all stages,
   ``value (N, ng)``, ``jacobian (N, ng, nz)``; write the numbers into the stage
   parameters (see :mod:`l4acados.transform`); let acados linearize (``rti_phase 1``);
   run the preparation hooks (e.g. covariance propagation and tightening);
2. *feedback*: with :math:`\bar x_0` set, solve the QP and take the full step
   (``rti_phase 2``).

SQP_RTI performs one such iteration per :meth:`solve`; SQP repeats them as acados' own SQP
does (see :mod:`l4acados.controllers._sqp_options` for what it hands to the QP solver and the
table of supported ``solver_options``): at the start of iteration :math:`i` the KKT residuals
``(stat, eq, ineq, comp)`` of :math:`w_i` are tested against ``nlp_solver_tol_*`` (status 0),
after ``nlp_solver_max_iter`` QPs it stops with status 2, on a failed QP with status 4. Under
a Gauss-Newton Hessian the iterates, iteration counts and statuses are those of acados on the
same model.
"""

from __future__ import annotations

import logging
import os
import time
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

import casadi as ca
import numpy as np

from l4acados._acados import acados_template, quiet
from l4acados._compat import horizon
from l4acados._exchange import (
    CMD_READ_ITERATE,
    CMD_SET_PARAMS,
    EXCHANGE_HEADER,
    EXCHANGE_SOURCE,
    exchange_sources,
)
from l4acados._output import capture
from l4acados.build import BuildInfo, build_ocp_solver, build_sim_solver
from l4acados.controllers._sqp_options import (
    TOL_NAMES,
    QpWarmStart,
    SqpOptions,
    apply_qp_tolerances,
    check_max_iter,
    check_tolerance,
    check_warm_start,
    sqp_options,
)
from l4acados.errors import (
    AcadosStatus,
    ExchangeError,
    L4acadosWarning,
    ResidualShapeError,
    ShapeError,
    SolverError,
    UnsupportedOcpError,
)
from l4acados.models.base import ResidualEvaluation, ResidualModel, check_model_dimensions
from l4acados.transform import Linearization, NominalModel, ParameterLayout, transform_ocp

__all__ = ["PreparationHook", "ResidualLearningMPC", "SolverStats"]

logger = logging.getLogger(__name__)


class PreparationHook(Protocol):
    """Runs after acados' preparation phase and before the QP of every SQP iteration."""

    needs_covariance: bool

    def after_preparation(self, mpc: ResidualLearningMPC, Z: np.ndarray,
                          evaluation: ResidualEvaluation | None) -> None: ...


@dataclass
class SolverStats:
    """Statistics of the last :meth:`ResidualLearningMPC.solve` (or prepare/feedback).

    acados' fields (``sqp_iter``, residuals per iteration, QP status and iterations per SQP
    iteration) next to our time split. :meth:`as_dict` adds ``statistics``, laid out as
    acados' ``get_stats("statistics")`` of an SQP solver: ``(8, sqp_iter + 1)``, rows
    ``iter, res_stat, res_eq, res_ineq, res_comp, qp_status, qp_iter, alpha``; column ``j``
    holds the residuals of iterate ``j`` (NaN where the loop did not evaluate them, e.g. the
    last iterate after ``max_iter`` QPs) and the QP that led to it (zeros in column 0).
    """

    sqp_iter: int = 0
    status: int = 0
    #: KKT residuals (stat, eq, ineq, comp) per iteration
    residuals: list[np.ndarray] = field(default_factory=list)
    qp_status: list[int] = field(default_factory=list)  #: per QP solved
    qp_iter: list[int] = field(default_factory=list)  #: per QP solved
    step_length: float = 1.0  #: alpha of every (FIXED_STEP) iteration
    time_residual_model: float = 0.0  #: s, batched model calls
    time_parameters: float = 0.0  #: s, reading the iterate, packing and setting parameters
    time_nominal: float = 0.0  #: s, nominal sensitivities outside acados (external mode)
    time_preparation: float = 0.0  #: s, acados rti_phase 1 (linearization, condensing)
    time_hooks: float = 0.0  #: s, preparation hooks (covariance propagation)
    time_feedback: float = 0.0  #: s, acados rti_phase 2 (QP)

    @property
    def time_total(self) -> float:
        return (self.time_residual_model + self.time_parameters + self.time_nominal
                + self.time_preparation + self.time_hooks + self.time_feedback)

    def statistics(self) -> np.ndarray:
        """acados' SQP statistics table ``(8, sqp_iter + 1)`` (see the class docstring)."""
        n = self.sqp_iter + 1
        S = np.zeros((8, n))
        S[0] = np.arange(n)
        S[1:5] = np.nan
        res = np.array(self.residuals).reshape(-1, 4)[:n]
        S[1:5, : res.shape[0]] = res.T
        m = min(len(self.qp_status), n - 1)
        S[5, 1 : m + 1] = self.qp_status[:m]
        S[6, 1 : m + 1] = self.qp_iter[:m]
        S[7, 1 : m + 1] = self.step_length
        return S

    def as_dict(self) -> dict[str, Any]:
        return {"sqp_iter": self.sqp_iter, "status": self.status,
                "residuals": np.array(self.residuals).reshape(-1, 4),
                "qp_status": np.array(self.qp_status, dtype=int),
                "qp_iter": np.array(self.qp_iter, dtype=int),
                "statistics": self.statistics(),
                "time_residual_model": self.time_residual_model,
                "time_parameters": self.time_parameters, "time_nominal": self.time_nominal,
                "time_preparation": self.time_preparation, "time_hooks": self.time_hooks,
                "time_feedback": self.time_feedback, "time_total": self.time_total}


_TOL_FIELDS = {f"tol_{n}": i for i, n in enumerate(TOL_NAMES)}
_QP_TOL_FIELDS = {f"qp_tol_{n}": i for i, n in enumerate(TOL_NAMES)}


class ResidualLearningMPC:
    """acados OCP solver for ``x⁺ = F(x, u) + B g(x, u)`` with an external residual ``g``.

    Parameters
    ----------
    ocp:
        An ordinary ``AcadosOcp`` for the nominal model (ERK / IRK continuous explicit or
        implicit dynamics, or DISCRETE), with its own parameters, costs and constraints.
        It is not modified.
    B:
        ``(nx, ng)`` map of the residual onto the state; default identity ``(nx, nx)``.
    residual_model:
        A :class:`ResidualModel` of ``z = [x, u]`` with ``ng`` outputs; ``None`` solves the
        nominal problem.
    linearization:
        ``"embedded"`` (nominal model inside acados, residual linearization as parameters)
        or ``"external"`` (affine dynamics ``A x + B u + c`` as parameters, nominal
        sensitivities from an acados integrator per stage).
    use_cython:
        Cython solver interface (default) or ctypes.
    cache_dir:
        Where generated code and builds go; default per user, or ``$L4ACADOS_CACHE_DIR``.
    hooks:
        :class:`PreparationHook` objects run between preparation and feedback.
    extra_files:
        Extra sources for the code export directory (used for custom update functions).
    nominal_sensitivities:
        External mode only: ``"integrator"`` (an ``AcadosSimSolver`` call per stage, as in
        the paper) or ``"casadi"`` (the same ERK scheme as one CasADi function mapped over
        all stages: one call per iteration; ERK and DISCRETE models). DISCRETE models
        always use the CasADi path.
    """

    def __init__(self, ocp: Any, B: np.ndarray | None = None,
                 residual_model: ResidualModel | None = None, *,
                 linearization: Linearization = "embedded", use_cython: bool = True,
                 cache_dir: str | os.PathLike | None = None,
                 hooks: Sequence[PreparationHook] = (),
                 extra_files: Mapping[str, str] | None = None,
                 nominal_sensitivities: Literal["integrator", "casadi"] = "integrator"):
        at = acados_template()
        if not isinstance(ocp, at.AcadosOcp):
            raise TypeError(f"ocp: expected an acados_template.AcadosOcp, got {type(ocp).__name__}")
        if residual_model is not None and not isinstance(residual_model, ResidualModel):
            raise TypeError(f"residual_model: expected a l4acados ResidualModel or None, got "
                            f"{type(residual_model).__name__}")
        if ocp.model.x is None or ocp.model.u is None:
            raise UnsupportedOcpError("ocp.model.x and ocp.model.u must be set")
        nx, nu = int(ocp.model.x.shape[0]), int(ocp.model.u.shape[0])
        try:
            self.N: int = horizon(ocp)
        except ValueError as exc:
            raise UnsupportedOcpError(str(exc)) from None
        if self.N < 1:
            raise UnsupportedOcpError(f"a horizon N >= 1 expected (solver_options.N_horizon "
                                      f"or dims.N), got {self.N}")
        self.nx, self.nu = nx, nu
        self.nz = nx + nu
        self.residual_model = residual_model
        self.B = self._check_B(B, nx, residual_model)
        self.ng = 0 if self.B is None else self.B.shape[1]
        check_model_dimensions(residual_model, self.nz, self.ng)  # before anything is built
        self.linearization = linearization
        self.hooks = tuple(hooks)
        self._nlp_solver_type = ocp.solver_options.nlp_solver_type
        so = ocp.solver_options
        # every option the loop cannot honour is refused here, before anything is built
        self._sqp: SqpOptions = sqp_options(so)
        self._qp_warm = QpWarmStart()
        if linearization == "external" and so.hessian_approx == "EXACT":
            warnings.warn("linearization='external' with hessian_approx='EXACT': the affine "
                          "dynamics carry no curvature, so the Hessian lacks the dynamics' "
                          "second-order terms (iterates differ from plain acados)",
                          L4acadosWarning, stacklevel=2)

        if nominal_sensitivities not in ("integrator", "casadi"):
            raise ValueError("nominal_sensitivities must be 'integrator' or 'casadi', got "
                             f"{nominal_sensitivities!r}")

        t0 = time.perf_counter()
        new_ocp, layout, nominal = transform_ocp(ocp, self.B, self.ng, linearization)
        self.layout: ParameterLayout = layout
        self.nominal: NominalModel = nominal
        files = _with_exchange(new_ocp, layout, self.N, dict(extra_files or {}))
        self.solver, self.build_info = build_ocp_solver(
            new_ocp, use_cython=use_cython, cache_dir=cache_dir, extra_files=files)
        self.build_infos: list[BuildInfo] = [self.build_info]
        self._sims: list[Any] = []
        self._F_jac: ca.Function | None = None
        if linearization == "external":
            self._setup_nominal_sensitivities(ocp, nominal, use_cython, cache_dir,
                                              nominal_sensitivities)
        logger.info("ResidualLearningMPC ready in %.2f s", time.perf_counter() - t0)

        # shared buffers of the C exchange (see l4acados._exchange): [command, status, data]
        self._zbuf = np.zeros(2 + self.N * self.nz)
        self._pbuf = np.zeros(2 + (self.N + 1) * layout.np_total)
        self._params = self._pbuf[2:].reshape(self.N + 1, layout.np_total)
        self._params[:] = new_ocp.parameter_values
        if layout.dt is not None:
            self._params[: self.N, layout.dt] = nominal.time_steps[:, None]
        for k in range(self.N + 1):
            self.solver.set(k, "p", self._params[k])
        self._hot_path_views()
        if self._nlp_solver_type == "SQP":
            self._apply_qp_tolerances()
        self._stats = SolverStats()
        self._prepared = False
        self._in_sqp = False
        self.last_evaluation: ResidualEvaluation | None = None

    # ------------------------------------------------------------------ setup
    @staticmethod
    def _check_B(B, nx: int, model: ResidualModel | None) -> np.ndarray | None:
        if model is None:
            if B is not None:
                raise ValueError("B given without a residual_model")
            return None
        B = np.eye(nx) if B is None else np.asarray(B, dtype=float)
        if B.ndim != 2 or B.shape[0] != nx or B.shape[1] < 1:
            raise ShapeError(f"B: expected shape ({nx}, ng) with ng >= 1, got {B.shape}")
        if not np.all(np.isfinite(B)):
            raise ShapeError("B: expected finite entries")
        ng = B.shape[1]
        if model.output_dim is not None and model.output_dim != ng:
            raise ResidualShapeError(f"residual_model has {model.output_dim} outputs, but B has "
                                     f"{ng} columns: expected them equal")
        return B

    def _setup_nominal_sensitivities(self, ocp, nominal: NominalModel, use_cython, cache_dir,
                                     how: str):
        if how == "casadi" and nominal.F is None:
            raise UnsupportedOcpError(
                f"nominal_sensitivities='casadi' needs an ERK or DISCRETE model, got "
                f"integrator_type {nominal.integrator}: use 'integrator'")
        if nominal.integrator == "DISCRETE" or how == "casadi":
            x, u, p = nominal.x, nominal.u, nominal.p
            dt = (ca.MX if isinstance(x, ca.MX) else ca.SX).sym("dt", 1)
            Fx = nominal.F(x, u, p, dt)
            jac = ca.jacobian(Fx, ca.vertcat(x, u))
            f = ca.Function("F_jac", [x, u, p, dt], [Fx, jac])
            self._F_jac = f.map(self.N)
            return
        at = acados_template()
        steps = np.unique(nominal.time_steps)
        for T in steps:
            sim = at.AcadosSim()
            sim.model = _copy_model_for_sim(ocp.model)
            so = sim.solver_options
            so.T = float(T)
            so.integrator_type = nominal.integrator
            so.num_stages = nominal.num_stages
            so.num_steps = nominal.num_steps
            so.newton_iter = ocp.solver_options.sim_method_newton_iter
            so.sens_forw = True
            so.sens_adj = False
            so.sens_hess = False
            so.sens_algebraic = False
            if self.layout.np_user:
                sim.parameter_values = np.zeros(self.layout.np_user)
            solver, info = build_sim_solver(sim, use_cython=use_cython, cache_dir=cache_dir)
            self._sims.append(solver)
            self.build_infos.append(info)
        index = {float(T): i for i, T in enumerate(steps)}
        self._sim_of_stage = [self._sims[index[float(T)]] for T in nominal.time_steps]

    # --------------------------------------------------------------- iteration
    def _hot_path_views(self) -> None:
        """Views into the exchange buffers and the expected shapes, made once, so that an
        iteration neither slices nor reshapes (the hot path of :meth:`preparation`)."""
        N, nz, ng, lay = self.N, self.nz, self.ng, self.layout
        self._Zview = self._zbuf[2:].reshape(N, nz)  # the iterate, as the C call wrote it
        self._shape_value, self._shape_jac = (N, ng), (N, ng, nz)
        self._shape_cov = (N, ng, ng)
        self._P_g = self._P_G = self._P_zhat = None
        if lay.mode == "embedded" and ng:
            P = self._params
            self._P_g = P[:N, lay.g]  # (N, ng) view
            self._P_G = P[:N, lay.G].reshape(N, ng, nz)  # (N, ng, nz) view, row-major
            self._P_zhat = P[:N, lay.zhat]  # (N, nz) view
            if not (np.shares_memory(self._P_G, P) and np.shares_memory(self._P_g, P)):
                raise AssertionError("parameter views must not be copies")  # layout bug

    def _exchange(self, buf: np.ndarray, command: float) -> None:
        buf[0], buf[1] = command, 1.0
        self.solver.custom_update(buf)
        if buf[1] != 0.0:
            raise ExchangeError(f"l4acados exchange command {command} failed with status "
                                f"{buf[1]} (buffer of {buf.size} entries)")

    def _read_iterate(self) -> np.ndarray:
        """The iterate ``Z = [x_k, u_k]_{k<N}`` ``(N, nz)``, one C call for all stages."""
        self._exchange(self._zbuf, CMD_READ_ITERATE)
        return self._Zview.copy()  # float64, C-contiguous: the model takes it as it is

    def _nominal_sensitivities(self, Z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``F(ẑ_k)`` ``(N, nx)`` and ``∂F/∂z(ẑ_k)`` ``(N, nx, nz)`` outside acados."""
        N, nx, nu = self.N, self.nx, self.nu
        lay = self.layout
        P = self._params[:N, lay.user]
        if self._F_jac is not None:
            F, J = self._F_jac(Z[:, :nx].T, Z[:, nx:].T, P.T, self.nominal.time_steps[None, :])
            F = np.asarray(F).T
            J = np.asarray(J).reshape(nx, N, nx + nu).transpose(1, 0, 2)  # horzcat of blocks
            return F, J
        F = np.empty((N, nx))
        J = np.empty((N, nx, nx + nu))
        for k in range(N):
            sim = self._sim_of_stage[k]
            sim.set("x", Z[k, :nx])
            sim.set("u", Z[k, nx:])
            if lay.np_user:
                sim.set("p", P[k])
            status = sim.solve()
            if status != 0:
                raise SolverError(status, where=f"integrator at stage {k}")
            F[k] = sim.get("x")
            J[k] = sim.get("S_forw")
        return F, J

    def _check_shapes(self, ev: ResidualEvaluation) -> None:
        """The model validated finiteness; here: the shapes this controller needs (three
        tuple comparisons in the common case)."""
        if (ev.value.shape == self._shape_value
                and (ev.jacobian is None or ev.jacobian.shape == self._shape_jac)
                and (ev.covariance is None or ev.covariance.shape == self._shape_cov)):
            return
        check_evaluation_shapes(ev, self.N, self.ng, self.nz,
                                     type(self.residual_model).__name__, "N")

    def _pack_and_set(self, Z: np.ndarray, ev: ResidualEvaluation | None) -> None:
        lay, N, nx, P = self.layout, self.N, self.nx, self._params
        if lay.mode == "embedded":
            if ev is not None:  # three strided copies into precomputed views
                self._P_g[...] = ev.value
                if ev.jacobian is not None:
                    self._P_G[...] = ev.jacobian
                else:
                    self._P_G[...] = 0.0
                self._P_zhat[...] = Z
        else:
            t0 = time.perf_counter()
            F, J = self._nominal_sensitivities(Z)
            self._stats.time_nominal += time.perf_counter() - t0
            if ev is not None:
                F = F + ev.value @ self.B.T
                if ev.jacobian is not None:
                    J = J + np.einsum("ij,njk->nik", self.B, ev.jacobian)
            A, Bu = J[:, :, :nx], J[:, :, nx:]
            c = F - np.einsum("nij,nj->ni", J, Z)
            P[:N, lay.A] = A.reshape(N, -1)
            P[:N, lay.B] = Bu.reshape(N, -1)
            P[:N, lay.c] = c
        if lay.np_total:  # stages 0..N-1, one C call
            self._exchange(self._pbuf, CMD_SET_PARAMS)

    def preparation(self) -> None:
        """Residual call, parameter update and acados' preparation phase (+ hooks)."""
        clock = time.perf_counter
        t_start = clock()
        model = self.residual_model
        if not self._in_sqp:  # an RTI preparation starts a new sampling time
            st = self._stats = SolverStats()
            if model is not None:
                model.on_new_sampling_time()
        else:
            st = self._stats
        t0 = clock()
        Z = self._read_iterate()
        t1 = clock()
        ev = None
        if model is not None:
            hooks = self.hooks
            cov = bool(hooks) and any(h.needs_covariance for h in hooks)
            ev = model.evaluate(Z, jacobian=True, covariance=cov)
            self._check_shapes(ev)
        t2 = clock()
        nominal_before = st.time_nominal
        self._pack_and_set(Z, ev)  # adds the nominal sensitivities to st.time_nominal
        t3 = clock()
        solver = self.solver
        solver.options_set("rti_phase", 1)
        capture.begin()  # acados' C output -> l4acados._output
        try:
            status = solver.solve()
        finally:
            capture.end()
        t4 = clock()
        self.last_evaluation = ev
        for h in self.hooks:
            h.after_preparation(self, Z, ev)
        t5 = clock()
        st.time_residual_model += (t0 - t_start) + (t2 - t1)
        st.time_parameters += (t1 - t0) + (t3 - t2) - (st.time_nominal - nominal_before)
        st.time_preparation += t4 - t3
        st.time_hooks += t5 - t4
        self._prepared = True
        # acados keeps reporting the status of the last QP from the preparation phase
        # (e.g. 4 after a failed QP), so only a NaN in the linearization counts here
        if status == AcadosStatus.NAN_DETECTED:
            raise SolverError(status, where="preparation")

    def feedback(self, *, raise_on_failure: bool = True) -> int:
        """QP solve and step (``rti_phase 2``); returns the acados status."""
        if not self._prepared:
            raise RuntimeError("feedback() called before preparation()")
        t0 = time.perf_counter()
        solver = self.solver
        solver.options_set("rti_phase", 2)
        capture.begin()  # acados' C output -> l4acados._output
        try:
            status = int(solver.solve())
        finally:
            capture.end()
        st = self._stats
        st.time_feedback += time.perf_counter() - t0
        st.sqp_iter += 1
        st.status = status
        self._prepared = False
        if status != 0:
            capture.poll()  # log what acados printed about it
            if raise_on_failure:
                raise SolverError(status, where="feedback")
        return status

    def _residuals(self) -> np.ndarray:
        return np.asarray(self.solver.get_residuals(recompute=True), dtype=float).ravel()

    def solve(self, *, raise_on_failure: bool = True) -> int:
        """SQP_RTI: one iteration (preparation, if not done yet, and feedback).

        SQP: iterate as acados' SQP (module docstring): status 0 when all KKT residuals are
        below tolerance, 2 (MAXITER) after ``nlp_solver_max_iter`` QPs, 4 (QP_FAILURE) when
        a QP fails, 1 on a NaN residual.
        """
        if self._nlp_solver_type == "SQP_RTI":
            if not self._prepared:
                self.preparation()
            return self.feedback(raise_on_failure=raise_on_failure)
        self._stats = SolverStats(step_length=self._sqp.step_length)
        if self.residual_model is not None and not self._prepared:
            t0 = time.perf_counter()
            self.residual_model.on_new_sampling_time()
            self._stats.time_residual_model += time.perf_counter() - t0
        if self._sqp.changed_qp_tol:
            self._apply_qp_tolerances()
        status = int(AcadosStatus.MAXITER)
        self._in_sqp = True
        try:
            status = self._sqp_loop()
        finally:
            self._in_sqp = False
        self._prepared = False
        self._stats.status = status
        if status != 0 and raise_on_failure:
            raise SolverError(status, where="SQP")
        return status

    def _sqp_loop(self) -> int:
        """acados' ``ocp_nlp_sqp`` loop, the QP steps taken through ``rti_phase`` 1/2."""
        opts, st = self._sqp, self._stats
        res = np.full(4, np.nan)
        for it in range(opts.max_iter + 1):
            last = it >= opts.max_iter
            if not last or opts.eval_residual_at_max_iter:
                if not self._prepared:
                    self.preparation()
                res = self._residuals()
                st.residuals.append(res)
                if np.isnan(res).any():
                    return int(AcadosStatus.NAN_DETECTED)
            else:  # acados stops after max_iter QPs without linearizing again
                return int(AcadosStatus.MAXITER)
            if np.all(res < opts.tol):
                return int(AcadosStatus.SUCCESS)
            if last:
                return int(AcadosStatus.MAXITER)
            # acados cold-starts the first QP of a solve, warm-starts the later ones
            self._set_qp_warm_start(0 if it == 0 else opts.qp_warm_start)
            status = self.feedback(raise_on_failure=False)
            qp_status, qp_iter = self._last_qp_info()
            st.qp_status.append(qp_status)
            st.qp_iter.append(qp_iter)
            if status != 0:  # QP failure (the RTI step reports QP MAXITER as success)
                return status
        return int(AcadosStatus.MAXITER)

    @property
    def _tol(self) -> np.ndarray:
        """NLP tolerances ``(stat, eq, ineq, comp)`` (read by the batch controller)."""
        return self._sqp.tol

    @property
    def _max_iter(self) -> int:
        return self._sqp.max_iter

    # ------------------------------------------------ QP options of the SQP loop
    def _apply_qp_tolerances(self) -> None:
        """Hand the QP solver the tolerances acados' SQP would give it."""
        apply_qp_tolerances(self.solver, self._sqp.qp_tol)
        self._sqp.changed_qp_tol = False

    def _set_qp_warm_start(self, warm: int) -> None:
        self._qp_warm.set(self.solver, warm)

    def _last_qp_info(self) -> tuple[int, int]:
        """``(qp_status, qp_iter)`` of the QP of the last feedback."""
        S = self.solver.get_stats("statistics")
        return int(S[1, -1]), int(S[2, -1])

    def solve_for_x0(self, x0: np.ndarray, *, raise_on_failure: bool = True) -> np.ndarray:
        """Fix the initial state to ``x0`` (nx,), solve, and return ``u0`` (nu,)."""
        x0 = np.asarray(x0, dtype=float).ravel()
        if x0.shape != (self.nx,):
            raise ShapeError(f"x0: expected shape ({self.nx},), got {x0.shape}")
        if not np.all(np.isfinite(x0)):
            raise ShapeError(f"x0: expected finite values, got {x0}")
        self.solver.set(0, "lbx", x0)
        self.solver.set(0, "ubx", x0)
        self.solve(raise_on_failure=raise_on_failure)
        return self.solver.get(0, "u")

    # ------------------------------------------------------------ pass-through
    def get(self, stage: int, field_: str) -> np.ndarray:
        """Like ``AcadosOcpSolver.get``; ``"p"`` returns the user's own parameters."""
        if field_ == "p":
            return self._params[stage, self.layout.user].copy()
        return self.solver.get(stage, field_)

    def set(self, stage: int, field_: str, value) -> None:
        """Like ``AcadosOcpSolver.set``; ``"p"`` sets the user's own parameters only."""
        if field_ == "p":
            v = np.asarray(value, dtype=float).ravel()
            if v.shape != (self.layout.np_user,):
                raise ShapeError(f"p at stage {stage}: expected shape ({self.layout.np_user},), "
                                 f"got {v.shape}")
            self._params[stage, self.layout.user] = v
            self.solver.set(stage, "p", self._params[stage])
            return
        self.solver.set(stage, field_, value)

    def get_solution(self) -> tuple[np.ndarray, np.ndarray]:
        """``(X (N+1, nx), U (N, nu))`` of the current iterate."""
        X = np.array([self.solver.get(k, "x") for k in range(self.N + 1)])
        U = np.array([self.solver.get(k, "u") for k in range(self.N)]).reshape(self.N, self.nu)
        return X, U

    def cost_set(self, stage: int, field_: str, value) -> None:
        self.solver.cost_set(stage, field_, value)

    def constraints_set(self, stage: int, field_: str, value) -> None:
        self.solver.constraints_set(stage, field_, value)

    def options_set(self, field_: str, value) -> None:
        """acados options; in SQP mode ``tol_*``, ``qp_tol_*``, ``max_iter`` and
        ``qp_warm_start`` act on our SQP loop as they act on acados' SQP.

        ``tol_X`` sets the NLP tolerance and, as in acados, the QP tolerance ``X``;
        ``qp_tol_X`` the QP tolerance only. Tolerances must be positive finite numbers.
        """
        if field_ == "rti_phase":
            raise ValueError("rti_phase is managed by ResidualLearningMPC: call preparation() "
                             "and feedback()")
        sqp = self._nlp_solver_type == "SQP"
        if field_ in _TOL_FIELDS:
            v = check_tolerance(field_, value)
            i = _TOL_FIELDS[field_]
            self._sqp.tol[i] = v
            if sqp:
                self._sqp.qp_tol[i] = v
                self._sqp.changed_qp_tol = True
            return
        if field_ in _QP_TOL_FIELDS:
            v = check_tolerance(field_, value)
            if sqp:
                self._sqp.qp_tol[_QP_TOL_FIELDS[field_]] = v
                self._sqp.changed_qp_tol = True
            else:
                self.solver.options_set(field_, v)
            return
        if field_ in ("max_iter", "nlp_solver_max_iter"):
            self._sqp.max_iter = check_max_iter(field_, value)
            return
        if field_ == "qp_warm_start":
            w = check_warm_start(field_, value)
            self._sqp.qp_warm_start = w
            if sqp:
                self._qp_warm.state = None  # set again before the next QP
            else:
                self.solver.options_set(field_, w)
            return
        if sqp and field_ == "warm_start_first_qp":
            if value:
                raise UnsupportedOcpError("warm_start_first_qp is not supported in SQP mode: "
                                          "the loop cold-starts the first QP of each solve")
            return
        if field_ == "globalization" and value != "FIXED_STEP":
            raise UnsupportedOcpError(f"globalization FIXED_STEP expected (full SQP steps, as "
                                      f"the residual model is evaluated per iteration), got "
                                      f"{value!r}")
        if sqp and field_ == "initialize_t_slacks" and value:
            raise UnsupportedOcpError("initialize_t_slacks is not supported in SQP mode: the "
                                      "loop does not initialize the slacks t at each solve")
        if field_ == "step_length":
            self._sqp.step_length = float(value)
        self.solver.options_set(field_, value)

    def get_stats(self) -> dict[str, Any]:
        """Statistics of the last solve (or preparation + feedback): ``sqp_iter``,
        ``status``, ``residuals`` ``(n, 4)`` per evaluated iterate, ``qp_status`` and
        ``qp_iter`` per QP, ``statistics`` (acados' SQP table, see :class:`SolverStats`)
        and the time split [s]."""
        st = self._stats
        if self._nlp_solver_type == "SQP_RTI" and st.sqp_iter == 1 and not st.qp_iter:
            qp_status, qp_iter = self._last_qp_info()  # the one QP of this RTI iteration
            st.qp_status.append(qp_status)
            st.qp_iter.append(qp_iter)
        return st.as_dict()

    def reset_stats(self) -> None:
        self._stats = SolverStats(step_length=self._sqp.step_length)

    def get_residuals(self) -> np.ndarray:
        """KKT residuals ``(stat, eq, ineq, comp)`` at the current iterate."""
        with quiet():
            return self._residuals()


def check_evaluation_shapes(ev: ResidualEvaluation, rows: int, ng: int, nz: int,
                                 model_name: str, rows_label: str) -> None:
    """Check ``value (rows, ng)``, ``jacobian (rows, ng, nz)`` and ``covariance
    (rows, ng, ng)`` (where given); :class:`ResidualShapeError` names the first mismatch."""
    expected = {"value": (rows, ng), "jacobian": (rows, ng, nz), "covariance": (rows, ng, ng)}
    for what, shape in expected.items():
        got = getattr(ev, what)
        if got is not None and got.shape != shape:
            raise ResidualShapeError(f"{model_name}: {what} expected shape {shape} "
                                     f"({rows_label} = {rows}, ng = {ng} = B.shape[1]), "
                                     f"got {got.shape}")


def _with_exchange(ocp, layout: ParameterLayout, N: int,
                   files: dict[str, str]) -> dict[str, str]:
    """Install the batched C exchange as the solver's custom update, forwarding to a custom
    update the OCP already has (e.g. zero-order GP-MPC's)."""
    so = ocp.solver_options
    inner = None
    if so.custom_update_filename:
        src, hdr = so.custom_update_filename, so.custom_update_header_filename
        if not hdr:
            raise UnsupportedOcpError("a custom update needs custom_update_header_filename too")
        for fname in (src, hdr):
            base = os.path.basename(fname)
            if base not in files:
                if not os.path.isfile(fname):
                    raise UnsupportedOcpError(
                        f"custom update file {fname!r}: expected it in extra_files or on disk")
                with open(fname) as fh:
                    files[base] = fh.read()
        inner = (os.path.basename(src), os.path.basename(hdr))
    files.update(exchange_sources(N=N, nx=layout.nx, nu=layout.nu, np_=layout.np_total,
                                  inner=inner))
    so.custom_update_filename = EXCHANGE_SOURCE
    so.custom_update_header_filename = EXCHANGE_HEADER
    so.custom_update_copy = False
    return files


def _copy_model_for_sim(model):
    at = acados_template()
    m = at.AcadosModel()
    m.name = f"{model.name}_nominal"
    for attr in ("x", "u", "p", "xdot", "z", "f_expl_expr", "f_impl_expr"):
        setattr(m, attr, getattr(model, attr))
    return m
