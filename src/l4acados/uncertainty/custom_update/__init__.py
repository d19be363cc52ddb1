r"""The compiled (BLASFEO) covariance propagation and tightening, as an acados custom update.

:func:`render_custom_update` renders this project's C template (``zogpmpc.in.c``,
``zogpmpc.in.h``, jinja2) for one :class:`~l4acados.uncertainty.tightening.TighteningLayout`.
The sources go into the solver's code export directory (``build_ocp_solver(extra_files=…)``)
and are named in ``solver_options.custom_update_filename`` /
``custom_update_header_filename`` with ``custom_update_copy = False``; acados' Makefile
compiles them into the solver library, and ``solver.custom_update(data)`` calls

.. math::
   \Sigma_{k+1} = (A_k + B_k K)\Sigma_k(A_k + B_k K)^\top + B_d\Sigma^d_k B_d^\top
                  + G\Sigma_w G^\top,\qquad
   \beta_j = \gamma_j\sqrt{(C_j + D_j K)\Sigma_k(C_j + D_j K)^\top + \sigma^2_{\ell,j}},

reading :math:`A_k, B_k, C_k, D_k` from the QP (the ``BAbt``, ``DCt`` blocks of acados'
``qp_in``, which ``ocp_nlp_get_at_stage`` also reads) and writing the
tightened bounds with ``ocp_nlp_constraints_model_set`` (:math:`\sigma^2_{\ell,j}`: the
predictive variance of a learned constraint row, passed in the update array; zero for every
other row): call it after ``rti_phase 1`` and
before ``rti_phase 2``. The data protocol is in :mod:`l4acados.uncertainty.tightening`; the
C side writes all :math:`\beta_j` back into the same array and keeps
:math:`\Sigma_0..\Sigma_N` in its memory, copied out by a separate (cheap) read command.

The generated functions are reached through macros in the header, so the C code needs no
model-specific capsule type: the sources do not depend on the (hash-derived) model name.

:func:`template_override` renders from another template text while a ``with`` block runs
(the tests build solvers from deliberately broken templates, to show that they fail).
"""

from __future__ import annotations

import contextlib
import copy
from collections.abc import Iterator
from importlib import resources
from typing import Any

from l4acados._compat import without_zoro_description
from l4acados.uncertainty.tightening import TighteningLayout

__all__ = ["CUSTOM_UPDATE_FILENAME", "CUSTOM_UPDATE_HEADER_FILENAME", "STATUS_MESSAGES",
           "TEMPLATE_NAMES", "packaged_template", "render_custom_update", "template_override",
           "with_custom_update"]

CUSTOM_UPDATE_FILENAME = "l4a_zogpmpc_update.c"
CUSTOM_UPDATE_HEADER_FILENAME = "l4a_zogpmpc_update.h"
#: the jinja2 templates: C source, header
TEMPLATE_NAMES = ("zogpmpc.in.c", "zogpmpc.in.h")
#: the update's status (``data[1]``, 0: ok) -> what went wrong
STATUS_MESSAGES = {-1: "data array of the wrong length", -2: "update before configuration",
                   -3: "unknown command", -4: "the solver has no QP memory"}

_overrides: dict[str, str] = {}


def packaged_template(name: str) -> str:
    """Text of the packaged template ``name`` (one of :data:`TEMPLATE_NAMES`)."""
    if name not in TEMPLATE_NAMES:
        raise ValueError(f"template: expected one of {TEMPLATE_NAMES}, got {name!r}")
    return resources.files(__name__).joinpath(name).read_text()


def _template(name: str) -> str:
    return _overrides[name] if name in _overrides else packaged_template(name)


@contextlib.contextmanager
def template_override(name: str, text: str) -> Iterator[None]:
    """Render template ``name`` (one of :data:`TEMPLATE_NAMES`) from ``text`` instead of
    the packaged file inside the ``with`` block (every :func:`render_custom_update` call,
    hence every controller built there). The rendered sources are part of the build key:
    a changed template gives its own solver."""
    if name not in TEMPLATE_NAMES:
        raise ValueError(f"template: expected one of {TEMPLATE_NAMES}, got {name!r}")
    if not isinstance(text, str):
        raise TypeError(f"text: expected the template as str, got {type(text).__name__}")
    before = _overrides.get(name)
    _overrides[name] = text
    try:
        yield
    finally:
        if before is None:
            del _overrides[name]
        else:
            _overrides[name] = before


def render_custom_update(layout: TighteningLayout) -> dict[str, str]:
    """``{filename: C source}`` of the custom update for ``layout``."""
    import jinja2

    env = jinja2.Environment(undefined=jinja2.StrictUndefined, keep_trailing_newline=True,
                             autoescape=False)
    nc, nc_e = layout.ng + layout.nh, layout.ng_e + layout.nh_e
    nc_max = max(nc, nc_e, 1)
    nx = layout.nx
    fields = layout.fields
    first = [f for f in fields if f.kind == "u"]
    path = [f for f in fields if f.stages and f.stages[-1] < layout.N]
    terminal = [f for f in fields if f.stages == (layout.N,)]
    ctx = {
        "tag": layout.tag(), "header": CUSTOM_UPDATE_HEADER_FILENAME,
        "N": layout.N, "nx": nx, "nu": layout.nu, "nd": layout.nd,
        "ng": layout.ng, "nh": layout.nh, "ng_e": layout.ng_e, "nh_e": layout.nh_e,
        "nc": nc, "nc_e": nc_e, "nc_max": nc_max,
        "bound_max": max([f.size for f in fields] + [1]),
        "cfg_len": layout.configure_len, "cfg_K": layout.cfg_K, "cfg_W": layout.cfg_W,
        "cfg_Bd": layout.cfg_Bd, "cfg_gamma": layout.cfg_gamma,
        "cfg_nominal": layout.cfg_nominal, "n_gamma": layout.n_gamma,
        "n_nominal": layout.n_nominal,
        "upd_len": layout.update_len, "upd_P0": layout.upd_P0, "upd_Sd": layout.upd_Sd,
        "upd_var": layout.upd_var,
        "upd_beta": layout.upd_beta, "read_len": layout.read_len,
        "first": first, "path": path, "terminal": terminal,
        "path_u": any(f.kind == "u" for f in path),
        "path_gh": any(f.kind in ("g", "h") for f in path),
        "terminal_gh": any(f.kind in ("g", "h") for f in terminal),
    }
    return {
        CUSTOM_UPDATE_FILENAME: env.from_string(_template("zogpmpc.in.c")).render(**ctx),
        CUSTOM_UPDATE_HEADER_FILENAME: env.from_string(_template("zogpmpc.in.h")).render(**ctx),
    }


def with_custom_update(ocp: Any) -> Any:
    """A copy of ``ocp`` (shallow; its solver options deep) whose solver compiles the
    rendered update as its custom update, without acados' own zoRO update (no
    ``zoro_description``)."""
    out = without_zoro_description(ocp)
    out.solver_options = so = copy.deepcopy(ocp.solver_options)
    so.custom_update_filename = CUSTOM_UPDATE_FILENAME
    so.custom_update_header_filename = CUSTOM_UPDATE_HEADER_FILENAME
    so.custom_update_copy = False
    return out
