"""What acados' setters take (``set``, ``cost_set``, ``constraints_set``), checked first.

acados ends the process on much that is wrong in a setter call: an unknown cost or
constraint field (``ocp_nlp_{cost,constraint}_dims_get_from_attr`` calls ``exit``), a wrong
width in the batch solver's batched setters (``exit``), a stage outside ``[0, N]`` in the
PyPI build (a segmentation fault), ``pi`` at stage ``N`` (written past its memory). Other
wrong input it takes and fails later (NaN values: status 1 or 4 in the next solve) or
takes wrongly (a matrix for a vector field, complex values). The controllers check every
value with the functions here before it reaches acados; which fields exist depends on the
acados version and the OCP (:func:`setter_fields`).
"""

from __future__ import annotations

import ctypes
from typing import Any

import numpy as np

from l4acados._compat import has_solver_option, horizon, solver_ocp
from l4acados.errors import NonFiniteError, ShapeError

__all__ = ["ITERATE_FIELDS", "MATRIX_FIELDS", "SETTER_FIELDS", "as_real", "check_field",
           "check_no_nan", "check_value", "field_width", "setter_fields"]

#: the fields acados' ``cost_set`` / ``constraints_set`` know on every version and OCP
#: (:func:`setter_fields` adds the cost ``scaling`` of acados >= 0.4 and ``uphi`` of BGP
#: constraints where they exist)
SETTER_FIELDS = {
    "cost_set": ("yref", "y_ref", "W", "Vx", "Vu", "Vz", "zl", "zu", "Zl", "Zu",
                 "ext_cost_num_hess"),
    "constraints_set": ("lbx", "ubx", "lbu", "ubu", "lg", "ug", "lh", "uh", "C", "D"),
}
#: fields that are matrices (the others are vectors)
MATRIX_FIELDS = frozenset(("W", "Vx", "Vu", "Vz", "ext_cost_num_hess", "C", "D"))
#: fields of the iterate: finite values only (bounds and references may be infinite)
ITERATE_FIELDS = frozenset(("x", "u", "z", "pi", "lam", "t", "sl", "su", "xdot_guess",
                            "z_guess"))
#: vector fields :func:`field_width` knows -> the acados module that holds their size
_WIDTH_MODULE = {**dict.fromkeys(("lbx", "ubx", "lbu", "ubu", "lg", "ug", "lh", "uh"),
                                 "constraint"),
                 **dict.fromkeys(("yref", "y_ref"), "cost"),
                 **dict.fromkeys(("x", "u", "pi", "lam", "sl", "su"), "")}


def setter_fields(ocp: Any) -> dict[str, tuple[str, ...]]:
    """The fields ``cost_set`` and ``constraints_set`` know for ``ocp`` on this acados."""
    c = ocp.constraints
    bgp = any(getattr(c, f"constr_type{s}", "BGH") == "BGP" for s in ("", "_0", "_e"))
    return {"cost_set": SETTER_FIELDS["cost_set"] + (
                ("scaling",) if has_solver_option("cost_scaling") else ()),
            "constraints_set": SETTER_FIELDS["constraints_set"] + (("uphi",) if bgp else ())}


def check_field(fields: dict[str, tuple[str, ...]], setter: str, stage: int, field: str,
                N: int) -> int:
    """``stage`` if acados' ``setter`` knows ``field`` there (``fields``: of
    :func:`setter_fields`), else a ``TypeError`` / ``ValueError``."""
    if type(field) is not str:
        raise TypeError(f"{setter}: field expected a str, got {type(field).__name__}")
    if setter != "set" and field not in fields[setter]:
        raise ValueError(f"{setter}: unknown field {field!r}; expected one of "
                         f"{', '.join(fields[setter])}")
    if field == "pi" and stage == N:
        raise ValueError(f"pi at stage {stage}: expected a stage < N = {N} (the multipliers "
                         f"of the dynamics; none after the last stage)")
    return stage


def check_no_nan(v: np.ndarray, what: str, finite: bool = False) -> np.ndarray:
    """``v`` (float) if no entry is NaN (with ``finite``: none infinite either), else a
    :class:`NonFiniteError` (acados would take it and fail in the next solve); infinite
    bounds are unbounded sides."""
    if finite:
        bad = v.size and not np.isfinite(v).all()
    else:
        bad = v.size and np.isnan(np.vdot(v, v))  # (a sum of squares: NaN only from a NaN)
    if bad:
        wrong = np.argwhere(~np.isfinite(v) if finite else np.isnan(v)).tolist()
        raise NonFiniteError(f"{what}: expected {'finite values' if finite else 'no NaN entries'}"
                             f", got {'non-finite' if finite else 'NaN'} at index {wrong}")
    return v


def as_real(value: Any, what: str) -> np.ndarray:
    """``value`` as a float array; ``None`` and complex values are a ``TypeError`` (numpy
    makes ``None`` a NaN and drops imaginary parts with a warning)."""
    if value is None or np.iscomplexobj(value):
        raise TypeError(f"{what}: expected real numbers, got "
                        f"{'None' if value is None else 'complex values'}")
    return np.asarray(value, dtype=float)


def check_value(value: Any, field: str, what: str) -> np.ndarray:
    """A value for acados' setters: a real float array, a vector (a scalar as one entry) or
    for :data:`MATRIX_FIELDS` a matrix, without NaN (finite for :data:`ITERATE_FIELDS`)."""
    v = as_real(value, what)
    if v.ndim == 0:
        v = v.reshape(1)
    elif v.ndim > 1 and field not in MATRIX_FIELDS:
        raise ShapeError(f"{what}: expected a vector, got shape {v.shape}")
    return check_no_nan(v, what, field in ITERATE_FIELDS)


def field_width(solver: Any, stage: int, field: str) -> int | None:
    """The length of the vector ``field`` at ``stage`` in a ctypes ``AcadosOcpSolver``
    (acados' ``ocp_nlp_*dims_get_from_attr``); ``None`` for other fields and for the
    Cython interface (whose setters check it themselves)."""
    module = _WIDTH_MODULE.get(field)
    lib = getattr(solver, "shared_lib", None)
    if module is None or lib is None:
        return None
    if field == "pi" and stage == horizon(solver_ocp(solver)):
        return 0  # (no dynamics after the last stage)
    vp, ci, cs = ctypes.c_void_p, ctypes.c_int, ctypes.c_char_p
    args = [ctypes.cast(p, vp).value for p in (solver.nlp_config, solver.nlp_dims,
                                               solver.nlp_out)]
    name = f"ocp_nlp_{module}_dims_get_from_attr" if module else "ocp_nlp_dims_get_from_attr"
    address = ctypes.cast(getattr(lib, name), vp).value  # (a prototype of our own)
    if not module:
        return int(ctypes.CFUNCTYPE(ci, vp, vp, vp, ci, cs)(address)(*args, stage,
                                                                  field.encode()))
    out = (ci * 2)(0, 0)
    ctypes.CFUNCTYPE(None, vp, vp, vp, ci, cs, ctypes.POINTER(ci))(address)(
        *args, stage, field.encode(), out)
    return int(out[0])
