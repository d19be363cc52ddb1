"""Batched data exchange with the solver in C, through acados' custom update slot.

Reading the iterate and writing the stage parameters stage by stage costs 3 Python→C
calls per stage (``get x``, ``get u``, ``set p``). Instead, the solver library gets a small
C function (compiled in as acados' *custom update*) that does the whole horizon in one
call, on a numpy buffer shared with Python (``solver.custom_update(buffer)`` passes its
memory without copying):

- ``buffer[0] = 10``: read the iterate, ``buffer[2:2 + N nz] = [x_k, u_k]_{k<N}``;
- ``buffer[0] = 11``: set the parameters of stages ``k < N`` from
  ``buffer[2 + k np : 2 + (k+1) np]``;
- any other command goes to an inner custom update (e.g. the zero-order GP-MPC one),
  compiled into the same translation unit.

``buffer[1]`` receives the status (0 ok, -1 buffer too short, -3 unknown command). The
sources carry the placeholder ``@L4A_MODEL_NAME@``, substituted by :mod:`l4acados.build`
when the model name (which contains the cache key) is known.
"""

from __future__ import annotations

__all__ = ["CMD_READ_ITERATE", "CMD_SET_PARAMS", "EXCHANGE_HEADER", "EXCHANGE_SOURCE",
           "MODEL_NAME_PLACEHOLDER", "exchange_sources"]

MODEL_NAME_PLACEHOLDER = "@L4A_MODEL_NAME@"
EXCHANGE_SOURCE = "l4a_exchange.c"
EXCHANGE_HEADER = "l4a_exchange.h"
CMD_READ_ITERATE = 10.0
CMD_SET_PARAMS = 11.0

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
/* l4acados: batched iterate/parameter exchange, N = {N}, nx = {nx}, nu = {nu}, np = {np}. */
#include "acados_c/ocp_nlp_interface.h"
#include "acados_solver_@L4A_MODEL_NAME@.h"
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

int l4a_exchange_update(@L4A_MODEL_NAME@_solver_capsule *capsule, double *data, int data_len)
{{
    const int cmd = (int) data[0];
    if (cmd == 10)
    {{
        if (data_len < 2 + L4A_X_N * L4A_X_NZ) {{ data[1] = -1; return -1; }}
        for (int k = 0; k < L4A_X_N; k++)
        {{
            double *zk = data + 2 + k * L4A_X_NZ;
            ocp_nlp_out_get(capsule->nlp_config, capsule->nlp_dims, capsule->nlp_out, k, "x", zk);
            ocp_nlp_out_get(capsule->nlp_config, capsule->nlp_dims, capsule->nlp_out, k, "u",
                            zk + L4A_X_NX);
        }}
        data[1] = 0;
        return 0;
    }}
    if (cmd == 11)
    {{
        if (data_len < 2 + L4A_X_N * L4A_X_NP) {{ data[1] = -1; return -1; }}
        for (int k = 0; k < L4A_X_N; k++)
            @L4A_MODEL_NAME@_acados_update_params(capsule, k, data + 2 + k * L4A_X_NP, L4A_X_NP);
        data[1] = 0;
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
