"""Batched data exchange with the solver in C, through acados' custom update slot.

Reading the iterate, writing the stage parameters and running a solver phase stage by stage
costs several Python→C calls per stage (``get x``, ``get u``, ``set p``) plus two per phase
(``options_set("rti_phase")``, ``solve``). Instead, the solver library gets a small C
function (compiled in as acados' *custom update*) that does each of these for the whole
horizon in one call, on a numpy buffer shared with Python (``solver.custom_update(buffer)``
passes its memory without copying):

- ``buffer[0] = 10``: read the iterate, ``buffer[2:2 + N nz + nx] = [x_0, u_0, ..., x_{N-1},
  u_{N-1}, x_N]`` (so that ``Z (N, nz)``, ``X (N+1, nx)`` and ``U (N, nu)`` are views of it);
  ``buffer[1] = 2`` (:data:`READ_NONFINITE`) when an entry of ``Z`` (the first ``N nz``) is
  not finite (NaN, ±inf: a bit test, so also under ``-ffast-math``), else 0;
- ``buffer[0] = 11`` (``12``): set the parameters of stages ``k < N`` (``k <= N``) from
  ``buffer[2 + k np : 2 + (k+1) np]``;
- ``buffer[0] = 21`` (``22``): ``rti_phase`` 1 (2) and ``solve``; ``buffer[1]`` = its status;
  after ``22``, with ``len >= 4``, also the QP's ``(qp_status, qp_iter)`` in ``buffer[2:4]``
  (acados' statistics table, what ``get_stats("statistics")[1:3, -1]`` gives after an RTI
  step), and :data:`QP_UNCONVERGED` is added to ``buffer[1]`` when that QP's status is not
  0: one read of ``buffer[1] == 0`` then says "status 0 and the QP converged";
- ``buffer[0] = 31`` (``32``): 11 (12), then 21: parameters and preparation in one call;
- ``buffer[0] = 13``: fix the initial state, ``lbx = ubx = buffer[2:2 + nx]`` at stage 0 (what
  ``solver.set(0, "lbx", x0)`` and ``set(0, "ubx", x0)`` do); ``buffer[1] = -2`` when stage
  0 does not bound every state (``nbx_0 != nx``: the caller falls back to ``set``);
- ``buffer[0] = 14``: read ``u_0`` into ``buffer[2:2 + nu]`` (what ``solver.get(0, "u")``
  reads);
- any other command goes to an inner custom update (e.g. the zero-order GP-MPC one),
  compiled into the same translation unit.

``buffer[1]`` receives the status: negative for the exchange (-1 buffer too short, -3
unknown command), the acados status (``>= 0``) after a phase (plus :data:`QP_UNCONVERGED`
after 22 as above; :data:`READ_NONFINITE` after 10). The sources carry the
placeholders ``@L4A_MODEL_NAME@`` and ``@L4A_MODEL_NAME_UPPER@`` (the name in upper case, as
acados' ``<NAME>_NBX0`` macro spells it), substituted by :mod:`l4acados.build` when the model
name (which contains the cache key) is known.

The engine calls the exchange directly on the solver library's custom update symbol
(:func:`exchange_call`), whichever Python interface the solver
has, so that the OCP solver needs no compiled Cython wrapper.
"""

from __future__ import annotations

import ctypes
import functools
import os
from collections.abc import Callable
from typing import Any

import numpy as np

from l4acados import _compat
from l4acados._native_call import caller_type
from l4acados.errors import UnsupportedOcpError

__all__ = ["CMD_FEEDBACK", "CMD_GET_U0", "CMD_PREPARE", "CMD_READ_ITERATE", "CMD_SET_PARAMS",
           "CMD_SET_PARAMS_PREPARE", "CMD_SET_X0", "EXCHANGE_HEADER", "EXCHANGE_SOURCE",
           "MODEL_NAME_PLACEHOLDER", "MODEL_NAME_UPPER_PLACEHOLDER", "QP_UNCONVERGED",
           "READ_NONFINITE", "exchange_call", "exchange_sources", "install_exchange"]

MODEL_NAME_PLACEHOLDER = "@L4A_MODEL_NAME@"
MODEL_NAME_UPPER_PLACEHOLDER = "@L4A_MODEL_NAME_UPPER@"
EXCHANGE_SOURCE = "l4a_exchange.c"
EXCHANGE_HEADER = "l4a_exchange.h"
CMD_READ_ITERATE = 10.0
CMD_SET_PARAMS = 11.0  #: stages k < N; + 1.0: k <= N
CMD_SET_X0 = 13.0  #: lbx = ubx = x0 at stage 0
CMD_GET_U0 = 14.0  #: u_0 into the buffer
CMD_PREPARE = 21.0  #: rti_phase 1 and solve
CMD_FEEDBACK = 22.0  #: rti_phase 2 and solve
CMD_SET_PARAMS_PREPARE = 31.0  #: stages k < N, then 21; + 1.0: k <= N
READ_NONFINITE = 2.0  #: buffer[1] after 10: an entry of Z is NaN or infinite
QP_UNCONVERGED = 1000.0  #: added to buffer[1] after 22 when the QP's status is not 0

_HEADER = """\
/* l4acados: batched iterate/parameter exchange (declarations). */
#ifndef L4A_EXCHANGE_H_
#define L4A_EXCHANGE_H_
#include "acados_solver_@L4A_MODEL_NAME@.h"

int l4a_exchange_init(@L4A_MODEL_NAME@_solver_capsule *capsule);
int l4a_exchange_update(@L4A_MODEL_NAME@_solver_capsule *capsule, double *data, int data_len);
int l4a_exchange_free(@L4A_MODEL_NAME@_solver_capsule *capsule);

#define custom_update_init_function(capsule) l4a_exchange_init(capsule)
#define custom_update_function(capsule, data, data_len) l4a_exchange_update(capsule, data, data_len)
#define custom_update_terminate_function(capsule) l4a_exchange_free(capsule)
#endif
"""

_SOURCE = """\
/* l4acados: batched iterate/parameter/phase exchange, N = {N}, nx = {nx}, nu = {nu}, np = {np}. */
#include "acados_c/ocp_nlp_interface.h"
#include "acados_solver_@L4A_MODEL_NAME@.h"
#include "l4a_acados_compat.h"
#include <stdint.h>
#include <string.h>
{inner_include}
#undef custom_update_init_function
#undef custom_update_function
#undef custom_update_terminate_function
#include "{header}"

#define L4A_X_N {N}
#define L4A_X_NX {nx}
#define L4A_X_NZ {nz}
#define L4A_X_NP {np}

int l4a_exchange_init(@L4A_MODEL_NAME@_solver_capsule *capsule)
{{
    (void) capsule;
{inner_init}
    return 0;
}}

int l4a_exchange_free(@L4A_MODEL_NAME@_solver_capsule *capsule)
{{
    (void) capsule;
{inner_free}
    return 0;
}}

static int l4a_phase(@L4A_MODEL_NAME@_solver_capsule *capsule, int phase)
{{
    ocp_nlp_solver_opts_set(capsule->nlp_config, capsule->nlp_opts, "rti_phase", &phase);
    return @L4A_MODEL_NAME@_acados_solve(capsule);
}}

/* 1 if some of the n doubles is NaN or infinite (all exponent bits set) */
static int l4a_nonfinite(const double *x, int n)
{{
    int bad = 0;
    for (int j = 0; j < n; j++)
    {{
        uint64_t b;
        memcpy(&b, x + j, sizeof b);
        bad |= (b & 0x7ff0000000000000ULL) == 0x7ff0000000000000ULL;
    }}
    return bad;
}}

/* the last QP's (qp_status, qp_iter) from acados' statistics table into data[0:2];
   returns that status (0 when there is no table) */
static double l4a_last_qp(@L4A_MODEL_NAME@_solver_capsule *capsule, double *data)
{{
    int m = 0, n = 0;
    double *stat = NULL;
    L4A_NLP_GET(capsule->nlp_config, capsule->nlp_solver, "stat_m", &m);
    L4A_NLP_GET(capsule->nlp_config, capsule->nlp_solver, "stat_n", &n);
    L4A_NLP_GET(capsule->nlp_config, capsule->nlp_solver, "stat", &stat);
    if (stat == NULL || m < 1 || n < 2) {{ data[0] = data[1] = 0.0; return 0.0; }}
    const double *row = stat + n * ((m < 2 ? m : 2) - 1);
    data[0] = row[0];
    data[1] = row[1];
    return row[0];
}}

int l4a_exchange_update(@L4A_MODEL_NAME@_solver_capsule *capsule, double *data, int data_len)
{{
    const int cmd = (int) data[0];
    if (cmd == 10)
    {{
        if (data_len < 2 + L4A_X_N * L4A_X_NZ + L4A_X_NX) {{ data[1] = -1; return -1; }}
        for (int k = 0; k < L4A_X_N; k++)
        {{
            double *zk = data + 2 + k * L4A_X_NZ;
            ocp_nlp_out_get(capsule->nlp_config, capsule->nlp_dims, capsule->nlp_out, k, "x", zk);
            ocp_nlp_out_get(capsule->nlp_config, capsule->nlp_dims, capsule->nlp_out, k, "u",
                            zk + L4A_X_NX);
        }}
        ocp_nlp_out_get(capsule->nlp_config, capsule->nlp_dims, capsule->nlp_out, L4A_X_N, "x",
                        data + 2 + L4A_X_N * L4A_X_NZ);
        data[1] = l4a_nonfinite(data + 2, L4A_X_N * L4A_X_NZ) ? 2.0 : 0.0;
        return 0;
    }}
    if (cmd == 11 || cmd == 12 || cmd == 31 || cmd == 32)
    {{
        const int stages = (cmd == 11 || cmd == 31) ? L4A_X_N : L4A_X_N + 1;
        if (data_len < 2 + stages * L4A_X_NP) {{ data[1] = -1; return -1; }}
        for (int k = 0; k < stages; k++)
            @L4A_MODEL_NAME@_acados_update_params(capsule, k, data + 2 + k * L4A_X_NP, L4A_X_NP);
        data[1] = (cmd > 30) ? (double) l4a_phase(capsule, 1) : 0.0;
        return 0;
    }}
    if (cmd == 13)
    {{
        if (data_len < 2 + L4A_X_NX) {{ data[1] = -1; return -1; }}
        if (@L4A_MODEL_NAME_UPPER@_NBX0 != L4A_X_NX) {{ data[1] = -2; return -2; }}
        L4A_CONSTRAINTS_MODEL_SET(capsule->nlp_config, capsule->nlp_dims, capsule->nlp_in,
                                  capsule->nlp_out, 0, "lbx", data + 2);
        L4A_CONSTRAINTS_MODEL_SET(capsule->nlp_config, capsule->nlp_dims, capsule->nlp_in,
                                  capsule->nlp_out, 0, "ubx", data + 2);
        data[1] = 0;
        return 0;
    }}
    if (cmd == 14)
    {{
        if (data_len < 2 + L4A_X_NZ - L4A_X_NX) {{ data[1] = -1; return -1; }}
        ocp_nlp_out_get(capsule->nlp_config, capsule->nlp_dims, capsule->nlp_out, 0, "u",
                        data + 2);
        data[1] = 0;
        return 0;
    }}
    if (cmd == 21 || cmd == 22)
    {{
        data[1] = (double) l4a_phase(capsule, cmd - 20);
        if (cmd == 22 && data_len >= 4 && l4a_last_qp(capsule, data + 2) != 0.0)
            data[1] += 1000.0;
        return 0;
    }}
{inner_update}
    data[1] = -3;
    return -3;
}}
"""


def exchange_sources(*, N: int, nx: int, nu: int, np_: int,
                     inner: tuple[str, str] | None = None) -> dict[str, str]:
    """``{filename: source}`` of the exchange custom update; ``inner`` is an optional
    ``(source filename, header filename)`` of a custom update to forward other commands to
    (it must define acados' ``custom_update_*_function`` names)."""
    if inner is None:
        inc = init = free = upd = ""
    else:
        src, hdr = inner
        inc = f'#include "{hdr}"\n#include "{src}"\n' + (
            "static int l4a_inner_init(@L4A_MODEL_NAME@_solver_capsule *c)\n"
            "{ custom_update_init_function(c); return 0; }\n"
            "static int l4a_inner_update(@L4A_MODEL_NAME@_solver_capsule *c, double *d, int n)\n"
            "{ custom_update_function(c, d, n); return 0; }\n"
            "static int l4a_inner_free(@L4A_MODEL_NAME@_solver_capsule *c)\n"
            "{ custom_update_terminate_function(c); return 0; }\n")
        init = "    l4a_inner_init(capsule);"
        free = "    l4a_inner_free(capsule);"
        upd = "    return l4a_inner_update(capsule, data, data_len);"
    source = _SOURCE.format(N=N, nx=nx, nu=nu, nz=nx + nu, np=np_, header=EXCHANGE_HEADER,
                            inner_include=inc, inner_init=init, inner_free=free,
                            inner_update=upd)
    return {EXCHANGE_SOURCE: source, EXCHANGE_HEADER: _HEADER}


def install_exchange(ocp, N: int, nx: int, nu: int, np_total: int,
                     files: dict[str, str]) -> dict[str, str]:
    """Install the exchange as ``ocp``'s custom update (``files`` gets its sources; a custom
    update the OCP already has, e.g. zero-order GP-MPC's, becomes the inner one)."""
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
    files.update(exchange_sources(N=N, nx=nx, nu=nu, np_=np_total, inner=inner))
    so.custom_update_filename = EXCHANGE_SOURCE
    so.custom_update_header_filename = EXCHANGE_HEADER
    so.custom_update_copy = False
    return files


#: ``int f(void *capsule, double *data, int len)``; the arguments are passed as ctypes
#: objects built once, so no conversion happens per call
_CUSTOM_UPDATE = ctypes.CFUNCTYPE(ctypes.c_int)


def exchange_call(solver: Any, buffer: np.ndarray) -> Callable[[], int]:
    """A call without arguments that runs ``solver``'s custom update on ``buffer`` (1-D,
    C-contiguous float64, kept alive by the caller): ``solver.custom_update(buffer)``
    without its per-call argument handling.

    For acados' ctypes ``AcadosOcpSolver`` (it has ``shared_lib`` and ``capsule``), the
    library symbol ``<name>_acados_custom_update`` called with the capsule, the buffer's
    address and its length, prebuilt: by the compiled caller of :mod:`l4acados._native_call`
    (GIL held, as Cython), else through :mod:`ctypes` (~1 µs more per call); for a Cython
    solver its bound ``custom_update`` on ``buffer``. Returns the C function's status.
    """
    if buffer.ndim != 1 or buffer.dtype != np.float64 or not buffer.flags.c_contiguous:
        raise ValueError("exchange buffer: expected a 1-D C-contiguous float64 array")
    lib = getattr(solver, "shared_lib", None)
    if lib is None:  # the Cython interface
        return functools.partial(solver.custom_update, buffer)
    address = ctypes.cast(_compat.custom_update_symbol(solver), ctypes.c_void_p).value
    capsule = solver.capsule
    capsule = capsule if isinstance(capsule, int) else ctypes.cast(capsule,
                                                                   ctypes.c_void_p).value
    caller = caller_type()
    if caller is not None:  # the compiled caller: as cheap as Cython's call
        return caller(address, capsule, buffer.ctypes.data, buffer.shape[0], buffer)
    fn = _CUSTOM_UPDATE(address)
    fn.argtypes = None  # the arguments below are ctypes objects already
    return functools.partial(fn, ctypes.c_void_p(capsule), ctypes.c_void_p(buffer.ctypes.data),
                             ctypes.c_int(buffer.shape[0]))
