"""l4acados: learning-based residual models in acados, and zero-order GP-MPC.

Nothing heavy happens at import time: acados is located, prepared and loaded on the
first solver build (see :mod:`l4acados._acados`).

Which acados: the one ``ACADOS_SOURCE_DIR`` names (built from source, acados' own
convention), else the PyPI build ``comma-deps-acados``. :func:`acados_template` returns
that acados' Python interface, so one OCP script runs on either::

    import l4acados
    at = l4acados.acados_template()
    ocp = at.AcadosOcp()

:func:`acados_installation` tells which acados is in use (kind, version, where, OpenMP,
renderer); ``l4acados info`` prints it.
"""

from __future__ import annotations

import importlib
from typing import Any

from l4acados.errors import AcadosStatus as AcadosStatus
from l4acados.errors import L4acadosError as L4acadosError
from l4acados.errors import QPNotConvergedWarning as QPNotConvergedWarning
from l4acados.models.base import ResidualEvaluation as ResidualEvaluation
from l4acados.models.base import ResidualModel as ResidualModel

__version__ = "0.1.0"

_LAZY = {
    "ResidualLearningMPC": "l4acados.controllers.residual_learning_mpc",
    "ZeroOrderGPMPC": "l4acados.controllers.zero_order_gpmpc",
    "BatchResidualLearningMPC": "l4acados.controllers.batch_residual_learning_mpc",
    "BatchSolveResult": "l4acados.controllers.batch_residual_learning_mpc",
    "BatchZeroOrderGPMPC": "l4acados.controllers.batch_zero_order_gpmpc",
    "Term": "l4acados.terms",
    "ParameterBuilder": "l4acados.terms",
    "StageLayout": "l4acados.terms",
    "LearnedCost": "l4acados.learned",
    "LearnedConstraint": "l4acados.learned",
    "capture_acados_output": "l4acados._output",
}




def acados_template() -> Any:
    """The ``acados_template`` module of the acados in use (prepared on first call)."""
    from l4acados._acados import acados_template as _at

    return _at()


def acados_installation() -> Any:
    """The :class:`~l4acados._acados.AcadosInstallation` in use (located on first call)."""
    from l4acados._acados import acados

    return acados()


def set_verbose(verbose: bool = True) -> None:
    """``verbose=True``: acados' C output (e.g. a line per failed QP) goes to stdout as
    acados prints it, as with ``L4ACADOS_VERBOSE=1``; ``False`` (the default): it is
    captured around every solve and build and re-emitted through ``logging`` (logger
    ``l4acados.acados``, one summary line per run); see :mod:`l4acados._output`."""
    from l4acados._output import set_verbose as _set_verbose

    _set_verbose(verbose)


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'l4acados' has no attribute {name!r}")
