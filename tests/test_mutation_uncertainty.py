"""Faults in the tightening that the other uncertainty tests let through (found by mutation).

- A learned model's predictive variance below zero (a GP's round-off) makes the total
  under the root negative: both backends must clamp it to zero (``max(·, 0)``), the C
  update included, so that the back-off is zero and the two backends agree at 1e-10.
- A learned ``h`` row that ``idx_lh_t`` lists although its lower bound is infinite keeps
  its place and still gains the variance (module docstring of
  :mod:`l4acados.uncertainty.tightening`).
- ``P0``/``W`` with a small negative eigenvalue (not round-off) are refused.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from l4acados import ZeroOrderGPMPC, acados_template
from l4acados.errors import ZoroDescriptionError
from l4acados.learned import LearnedConstraint
from l4acados.models import CallableResidualModel
from l4acados.uncertainty import tightening_layout
from l4acados.uncertainty.tightening import LearnedRows, check_matrix, noise_matrix
from test_uncertainty_custom_update import B_D, NU, NX, N
from test_zogpmpc_learned_constraint import (
    NZ,
    PROB,
    dyn_model,
    ell_a,
    ell_a_jac,
    ocp_,
    set_iterate,
)
from test_zogpmpc_learned_constraint import terms as learned_terms

#: the learned variance of row 1 of h: far below zero, so that the total is negative
NEG = -5.0


def negative_var(z):
    return np.full((z.shape[0], 1, 1), NEG)


def test_a_negative_total_variance_gives_a_zero_backoff_in_both_backends(cache_dir):
    ma = CallableResidualModel(ell_a, ell_a_jac, covariance=negative_var, input_dim=NZ,
                               output_dim=1)
    t = learned_terms()
    t[0] = LearnedConstraint(ma, rows=[1], tighten=True)
    # the same OCP and layout as test_zogpmpc_learned_constraint: its solver, cached
    mpc = ZeroOrderGPMPC(ocp_("zo_learned_con"), B_D, dyn_model(), terms=t,
                         probability=PROB, cache_dir=cache_dir)
    mpc.set_initial_covariance(1e-3 * np.eye(NX))
    mpc.set_process_noise(1e-3 * np.eye(NX))
    mpc.set_feedback_gain(0.2 * np.ones((NU, NX)))
    got = {}
    for backend in ("c", "numpy"):
        mpc.backend = backend
        set_iterate(mpc.set, np.random.default_rng(4))
        mpc.preparation()
        got[backend] = mpc.get_backoffs()
    mpc.backend = "c"
    lay = mpc.tightening
    for key in ("lh", "uh"):
        j = lay.field(key).idx.index(1)  # the column of h row 1
        for b in got.values():
            assert np.all(b[key][1:N, j] == 0.0), (key, b[key][1:N, j])
            assert np.all(np.isfinite(b[key][1:N]))
        # the other learned row (positive variance) is not zero
        j2 = lay.field(key).idx.index(2)
        assert np.all(got["c"][key][1:N, j2] > 1e-3)
    for key in got["c"]:
        np.testing.assert_allclose(got["c"][key], got["numpy"][key], rtol=0, atol=1e-10,
                                   err_msg=key)


def h_ocp():
    at = acados_template()
    ocp = at.AcadosOcp()
    ocp.model.name = "layout_learned"
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    ocp.model.x, ocp.model.u = x, u
    ocp.model.con_h_expr = ca.vertcat(x[0] * u, x[1])
    ocp.dims.N = 4
    c = ocp.constraints
    c.lh, c.uh = np.array([-1e10, -1.0]), np.array([1.0, 1e10])
    return ocp


def test_a_listed_learned_row_with_an_infinite_side_gains_the_variance():
    learned = [LearnedRows(terminal=False, rows=(0, 1), outputs=(1, 0), stages=(0, 1, 2, 3),
                           m=2)]
    lay = tightening_layout(h_ocp(), {"idx_lh_t": [0]}, nd=0, learned=learned)
    lh, uh = lay.field("lh"), lay.field("uh")
    # lh: row 0 listed (infinite side, kept, with its variance), row 1 finite: appended
    assert lh.idx == (0, 1) and lh.var_src == ((0, 1), (0, 0)) and lh.learned
    # uh: only row 0 has a finite upper bound; row 1 (infinite, not listed) stays out
    assert uh.idx == (0,) and uh.var_src == ((0, 1),)
    assert lay.n_var == 3 * (2 + 1)


@pytest.mark.parametrize("eig", [-1e-6, -1e-3])
def test_a_slightly_indefinite_covariance_is_refused(eig):
    M = np.diag([1.0, eig])
    with pytest.raises(ZoroDescriptionError, match="positive semi-definite"):
        check_matrix(M, (2, 2), "P0_mat", psd=True)
    with pytest.raises(ZoroDescriptionError, match="positive semi-definite"):
        noise_matrix(M, None, 2)


def test_round_off_below_zero_is_accepted():
    M = np.diag([1.0, -1e-13])
    np.testing.assert_array_equal(check_matrix(M, (2, 2), "P0_mat", psd=True), M)
    np.testing.assert_array_equal(noise_matrix(M, None, 2), M)

