"""Exceptions and warnings of l4acados.

Every error is an :class:`L4acadosError` and, where it fits, also a built-in
(``ValueError`` for wrong values and shapes, ``TypeError`` for wrong types,
``RuntimeError`` for failures at run time), so ``except ValueError`` keeps working.
Messages say what was expected and what came.
"""

from __future__ import annotations

import enum


class L4acadosError(Exception):
    """Base class of all l4acados errors."""


class L4acadosWarning(UserWarning):
    """Base class of all l4acados warnings."""


class QPNotConvergedWarning(L4acadosWarning):
    """A QP of an SQP(-RTI) iteration stopped unconverged (QP status ``!= 0``, in practice
    2: ``qp_solver_iter_max`` reached) and acados applied its step anyway, reporting status
    0. The controllers count every such QP (``get_stats()["qp_unconverged"]``, the total in
    ``qp_unconverged_total``) and warn once per run of them; filter it with
    ``warnings.filterwarnings("ignore", category=QPNotConvergedWarning)`` or
    ``"error"`` to stop at the first one."""


class ShapeError(L4acadosError, ValueError):
    """An array has the wrong shape."""


class ResidualShapeError(ShapeError):
    """A residual model's input or output has the wrong shape."""


class ResidualDtypeError(L4acadosError, TypeError):
    """A residual model returned something that is not a real floating-point array."""


class NonFiniteError(L4acadosError, ValueError):
    """NaN or Inf where finite numbers are needed (caught before anything reaches acados)."""


class UnsupportedOcpError(L4acadosError, ValueError):
    """The OCP uses something the transformation cannot handle; nothing was changed."""


class AcadosNotFoundError(L4acadosError, ImportError):
    """acados (the ``comma-deps-acados`` package) or a working ``casadi`` is missing."""


class BuildError(L4acadosError, RuntimeError):
    """Generating or compiling a solver failed; the message carries the compiler output."""


class AcadosStatus(enum.IntEnum):
    """Return codes of acados solvers, with readable messages."""

    SUCCESS = 0
    NAN_DETECTED = 1
    MAXITER = 2
    MINSTEP = 3
    QP_FAILURE = 4
    READY = 5

    @property
    def message(self) -> str:
        """The readable message of this status."""
        return _STATUS_MESSAGES[self]

    @classmethod
    def from_code(cls, code: int) -> AcadosStatus | int:
        """The :class:`AcadosStatus` of ``code``, or ``int(code)`` for a code acados does not
        define."""
        try:
            return cls(int(code))
        except ValueError:
            return int(code)


_STATUS_MESSAGES = {
    AcadosStatus.SUCCESS: "success",
    AcadosStatus.NAN_DETECTED: "NaN detected in the solver",
    AcadosStatus.MAXITER: "maximum number of SQP iterations reached without convergence",
    AcadosStatus.MINSTEP: "minimum step size reached in the globalization",
    AcadosStatus.QP_FAILURE: "the QP solver failed",
    AcadosStatus.READY: "solver ready (nothing solved yet)",
}


class SolverError(L4acadosError, RuntimeError):
    """acados returned a non-zero status; ``.status`` holds it."""

    def __init__(self, status: AcadosStatus | int, where: str = "solve"):
        self.status = AcadosStatus.from_code(status)
        msg = self.status.message if isinstance(self.status, AcadosStatus) else "unknown status"
        super().__init__(f"acados {where} returned status {int(self.status)} ({msg})")


class PropagationError(L4acadosError, RuntimeError):
    """The covariance propagation could not run or has no result yet."""


class ZoroDescriptionError(L4acadosError, ValueError):
    """The ``ZoroDescription`` (or a setting derived from it) does not fit the OCP."""


class UnsupportedGPModelError(L4acadosError, TypeError):
    """The requested path or approximation does not cover this GPyTorch model."""


class ExchangeError(L4acadosError, RuntimeError):
    """The batched C exchange with the solver reported a failure (a bug, not bad input)."""


class StudyError(L4acadosError, ValueError):
    """A study's task list or output folder is inconsistent (duplicate ids, unknown
    dependencies, a ``--resume`` whose recorded settings differ from the requested ones)."""


class OptionalDependencyError(L4acadosError, ImportError):
    """An optional extra (e.g. ``l4acados[ray]``) is needed for what was asked."""


class BatchSolverError(SolverError):
    """Some instances of a batched solve failed; ``.result`` holds every instance's status
    (a :class:`~l4acados.controllers.batch_residual_learning_mpc.BatchSolveResult`) and
    ``.failed`` the indices of the failed ones. The other instances were solved."""

    def __init__(self, result, where: str = "solve"):
        self.result = result
        self.failed = [int(i) for i in result.failed]
        codes = [int(result.status[i]) for i in self.failed]
        worst = max(codes, key=lambda c: (c != 0, c)) if codes else 0
        L4acadosError.__init__(self, f"acados {where}: {len(self.failed)} of "
                               f"{result.status.size} instances failed: {result.describe()}")
        self.status = AcadosStatus.from_code(worst)


class TermError(L4acadosError, ValueError):
    """A learned cost or constraint term does not fit the OCP (rows out of range or
    repeated, bounds given where the OCP's apply, penalties without slacks)."""
