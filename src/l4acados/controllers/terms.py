"""Kept importable: the terms moved down to :mod:`l4acados.terms` (the transformation's layer)."""

from l4acados.terms import *  # noqa: F403
from l4acados.terms import __all__ as __all__  # noqa: F401
