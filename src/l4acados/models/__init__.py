"""Residual models: the contract and its implementations.

Framework-specific models (PyTorch, GPyTorch, JAX) are imported lazily, so that
``import l4acados.models`` does not import torch or jax.
"""

from __future__ import annotations

import importlib
from typing import Any

from l4acados.models.base import ResidualEvaluation as ResidualEvaluation
from l4acados.models.base import ResidualModel as ResidualModel
from l4acados.models.callable import CallableResidualModel as CallableResidualModel
from l4acados.models.callable import (
    FiniteDifferenceResidualModel as FiniteDifferenceResidualModel,
)
from l4acados.models.features import FeatureSelector as FeatureSelector

_LAZY = {
    "PyTorchResidualModel": "l4acados.models.pytorch",
    "PyTorchFeatureSelector": "l4acados.models.pytorch",
    "GPyTorchResidualModel": "l4acados.models.gpytorch",
    "SubsetOfRegressors": "l4acados.models.gpytorch",
    "VoidDataStrategy": "l4acados.models.gpytorch",
    "VOID_DATA_STRATEGY": "l4acados.models.gpytorch",
    "RecordDataStrategy": "l4acados.models.gpytorch",
    "OnlineLearningStrategy": "l4acados.models.gpytorch",
    "residual_targets": "l4acados.models.gpytorch",
    "JAXResidualModel": "l4acados.models.jax",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'l4acados.models' has no attribute {name!r}")
