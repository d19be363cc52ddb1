"""l4acados: learning-based residual models in acados, and zero-order GP-MPC.

Nothing heavy happens at import time: acados is located, prepared and loaded on the
first solver build (see :mod:`l4acados._acados`).
"""

from __future__ import annotations

import importlib
from typing import Any

from l4acados.errors import AcadosStatus as AcadosStatus
from l4acados.errors import L4acadosError as L4acadosError
from l4acados.models.base import ResidualEvaluation as ResidualEvaluation
from l4acados.models.base import ResidualModel as ResidualModel

__version__ = "0.1.0"

_LAZY = {
    "ResidualLearningMPC": "l4acados.controllers.residual_learning_mpc",
    "ZeroOrderGPMPC": "l4acados.controllers.zero_order_gpmpc",
    "BatchResidualLearningMPC": "l4acados.controllers.batch_residual_learning_mpc",
    "BatchSolveResult": "l4acados.controllers.batch_residual_learning_mpc",
    "BatchZeroOrderGPMPC": "l4acados.controllers.batch_zero_order_gpmpc",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'l4acados' has no attribute {name!r}")
