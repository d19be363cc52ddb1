"""Zero-order GP-MPC tightens learned constraint rows by their model's predictive variance.

A learned row :math:`h_j = h_{\\text{nom},j} + \\ell_o(z)` with ``tighten=True`` is moved
inwards by

.. math:: \\beta_j = \\gamma_j \\sqrt{(C_j + D_j K)\\,\\Sigma_k\\,(C_j + D_j K)^\\top
          + \\sigma^2_{\\ell,o}(\\hat z_k)},

:math:`C_j, D_j` the Jacobians of :math:`h_j` *including* the model's Jacobian. Here
nothing of the controller's bookkeeping is trusted: :math:`\\Sigma_k` comes from the
recursion written out here along CasADi Jacobians of the dynamics at the iterate,
:math:`C_j, D_j` from CasADi Jacobians of :math:`h_\\text{nom}` plus the analytic
Jacobian of :math:`\\ell`, :math:`\\sigma^2` from the analytic variance, and the bounds
from the QP acados solves (``get_from_qp_in``, the constraint values at the
iterate added back, as in ``test_zogpmpc_qp_bounds``); both backends, the single and the
batched front, to 1e-10. The problem has a learned row added to an existing ``h`` row
(also listed in the ``ZoroDescription``), two appended path rows (one with variance and
finite bounds on both sides, one mean-only with an infinite lower bound that the
description tightens by :math:`\\Sigma` only) and an appended terminal row with an upper
bound only. Mean-only rows and infinite sides keep their nominal bounds.

A GPyTorch exact GP as the learned model: the variance is the one of GPyTorch's own
posterior, and every model is called once per iteration (mean, Jacobian and variance).
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from l4acados import BatchZeroOrderGPMPC, ResidualLearningMPC, ZeroOrderGPMPC, acados_template
from l4acados.errors import ShapeError, TermError
from l4acados.learned import INFINITY, LearnedConstraint
from l4acados.models import CallableResidualModel, FiniteDifferenceResidualModel
from l4acados.uncertainty import gamma_from_probability
from test_uncertainty_custom_update import (
    B_D,
    ND,
    NU,
    NX,
    N,
    dynamics,
    g,
    g_cov,
    g_jac,
    h_path,
    h_terminal,
)

TOL = 1e-10
NZ = NX + NU
P_LH, P_UH, P_UH_E = 0.9, 0.95, 0.97


# ------------------------------------------------------------------ learned functions
def ell_a(z):  # added to h row 1
    return (0.3 * np.sin(z[:, 0]) + 0.2 * z[:, 3] * z[:, 1])[:, None]


def ell_a_jac(z):
    J = np.zeros((z.shape[0], 1, NZ))
    J[:, 0, 0] = 0.3 * np.cos(z[:, 0])
    J[:, 0, 3] = 0.2 * z[:, 1]
    J[:, 0, 1] = 0.2 * z[:, 3]
    return J


def ell_a_var(z):
    return (0.01 * (1.0 + z[:, 0] ** 2))[:, None, None]


def ell_b(z):  # two appended rows
    return np.stack([z[:, 0] * z[:, 2] + 0.5 * z[:, 4], np.cos(z[:, 1]) - 0.3 * z[:, 3]],
                    axis=1)


def ell_b_jac(z):
    J = np.zeros((z.shape[0], 2, NZ))
    J[:, 0, 0], J[:, 0, 2], J[:, 0, 4] = z[:, 2], z[:, 0], 0.5
    J[:, 1, 1], J[:, 1, 3] = -np.sin(z[:, 1]), -0.3
    return J


def ell_b_cov(z):
    c = np.zeros((z.shape[0], 2, 2))
    c[:, 0, 0] = 0.02 + 0.01 * z[:, 2] ** 2
    c[:, 1, 1] = 0.03 + 0.01 * np.tanh(z[:, 4])
    c[:, 0, 1] = c[:, 1, 0] = 0.001  # off-diagonal: not used (rows are tightened alone)
    return c


def ell_e(x):  # appended terminal row (a model of x)
    return (0.4 * x[:, 0] * x[:, 1] + 0.1 * x[:, 2] ** 2)[:, None]


def ell_e_jac(x):
    J = np.zeros((x.shape[0], 1, NX))
    J[:, 0, 0], J[:, 0, 1], J[:, 0, 2] = 0.4 * x[:, 1], 0.4 * x[:, 0], 0.2 * x[:, 2]
    return J


def ell_e_var(x):
    return (0.015 + 0.005 * x[:, 1] ** 2)[:, None, None]


def models():
    return (CallableResidualModel(ell_a, ell_a_jac, covariance=ell_a_var, input_dim=NZ,
                                  output_dim=1),
            CallableResidualModel(ell_b, ell_b_jac, covariance=ell_b_cov, input_dim=NZ,
                                  output_dim=2),
            CallableResidualModel(ell_e, ell_e_jac, covariance=ell_e_var, input_dim=NX,
                                  output_dim=1))


def terms():
    ma, mb, me = models()
    return [LearnedConstraint(ma, rows=[1], tighten=True),
            LearnedConstraint(mb, lower=[-3.0, -INFINITY], upper=[3.0, 2.0],
                              tighten=[True, False]),
            LearnedConstraint(me, stage="terminal", upper=2.5, tighten=True)]


# h rows after the transformation: 0, 1 nominal (1 + ell_a), 2, 3 appended (ell_b)
LH, UH = np.array([-10.0, -10.0, -3.0, -INFINITY]), np.array([10.0, 10.0, 3.0, 2.0])
LH_E, UH_E = np.array([-10.0, -INFINITY]), np.array([10.0, 2.5])
#: per field: tightened h row -> (model variance function, output) or None (Σ only)
EXPECTED = {
    "lh": {1: (ell_a_var, 0), 2: (ell_b_cov, 0)},
    "uh": {0: None, 3: None, 1: (ell_a_var, 0), 2: (ell_b_cov, 0)},
    "lh_e": {0: None},
    "uh_e": {1: (ell_e_var, 0)},
}


def ocp_(name, idx_uh=(0, 3)):
    at = acados_template()
    ocp = at.AcadosOcp()
    m = at.AcadosModel()
    m.name = name
    x, u = ca.SX.sym("x", NX), ca.SX.sym("u", NU)
    m.x, m.u = x, u
    m.disc_dyn_expr = dynamics(x, u)
    m.con_h_expr = h_path(x, u)
    m.con_h_expr_e = h_terminal(x)
    ocp.model = m
    ocp.dims.N = N
    ocp.cost.cost_type = ocp.cost.cost_type_e = "LINEAR_LS"
    ocp.cost.W = 0.1 * np.eye(NZ)
    ocp.cost.W_e = 0.1 * np.eye(NX)
    ocp.cost.Vx = np.vstack([np.eye(NX), np.zeros((NU, NX))])
    ocp.cost.Vu = np.vstack([np.zeros((NX, NU)), np.eye(NU)])
    ocp.cost.Vx_e = np.eye(NX)
    ocp.cost.yref = np.zeros(NZ)
    ocp.cost.yref_e = np.zeros(NX)
    c = ocp.constraints
    c.idxbu, c.lbu, c.ubu = np.arange(2), -4.0 * np.ones(2), 4.0 * np.ones(2)
    c.lh, c.uh = LH[:2].copy(), UH[:2].copy()
    c.lh_e, c.uh_e = LH_E[:1].copy(), UH_E[:1].copy()
    c.x0 = np.zeros(NX)
    so = ocp.solver_options
    so.tf = N * 0.1
    so.integrator_type = "DISCRETE"
    so.nlp_solver_type = "SQP_RTI"
    so.qp_solver = "PARTIAL_CONDENSING_HPIPM"
    so.hessian_approx = "GAUSS_NEWTON"
    z = at.ZoroDescription()
    z.W_mat = 1e-3 * np.eye(NX)
    z.idx_lh_t, z.idx_uh_t = [1], list(idx_uh)  # 3: the appended mean-only row
    z.idx_lh_e_t = [0]
    ocp.zoro_description = z
    return ocp


def dyn_model():
    return CallableResidualModel(g, g_jac, covariance=g_cov, input_dim=NZ, output_dim=ND)


PROB = {"lh": P_LH, "uh": P_UH, "lh_e": 0.8, "uh_e": P_UH_E}


@pytest.fixture(scope="module")
def mpc(cache_dir):
    return ZeroOrderGPMPC(ocp_("zo_learned_con"), B_D, dyn_model(), terms=terms(),
                          probability=PROB, cache_dir=cache_dir)


@pytest.fixture(scope="module", params=[("list", "c"), ("list", "numpy"), ("auto", "c")],
                ids=["list-c", "list-numpy", "auto-c"])
def batch(cache_dir, request):
    # "auto": acados' batch solver where this acados has one (v0.6), else the list
    backend, unc = request.param
    return BatchZeroOrderGPMPC(ocp_("zo_learned_con"), 2, B_D, dyn_model(), terms=terms(),
                               probability=PROB, cache_dir=cache_dir, backend=backend,
                               uncertainty_backend=unc)


# ------------------------------------------------------------------ the reference
_x, _u = ca.SX.sym("x", NX), ca.SX.sym("u", NU)
JAC_F = ca.Function("jf", [_x, _u], [ca.jacobian(dynamics(_x, _u), _x),
                                     ca.jacobian(dynamics(_x, _u), _u)])
H_NOM = ca.Function("h", [_x, _u], [h_path(_x, _u), ca.jacobian(h_path(_x, _u), _x),
                                    ca.jacobian(h_path(_x, _u), _u)])
H_NOM_E = ca.Function("he", [_x], [h_terminal(_x), ca.jacobian(h_terminal(_x), _x)])


def learned_h(X, U):
    """Values ``(N, 4)``, ``(2,)`` and Jacobians ``C (N, 4, nx)``, ``D (N, 4, nu)``,
    ``C_e (2, nx)`` of the transformed h at the iterate, model Jacobians included."""
    Z = np.hstack([X[:N], U])
    val, C, D = np.zeros((N, 4)), np.zeros((N, 4, NX)), np.zeros((N, 4, NU))
    for k in range(N):
        h, hx, hu = (np.asarray(a) for a in H_NOM(X[k], U[k]))
        val[k, :2], C[k, :2], D[k, :2] = h.ravel(), hx, hu
    La, Lb = ell_a_jac(Z), ell_b_jac(Z)
    val[:, 1] += ell_a(Z)[:, 0]
    C[:, 1] += La[:, 0, :NX]
    D[:, 1] += La[:, 0, NX:]
    val[:, 2:] = ell_b(Z)
    C[:, 2:] = Lb[:, :, :NX]
    D[:, 2:] = Lb[:, :, NX:]
    he, hex_ = (np.asarray(a) for a in H_NOM_E(X[N]))
    val_e = np.array([he.item(), ell_e(X[N:])[0, 0]])
    C_e = np.vstack([hex_.reshape(1, NX), ell_e_jac(X[N:])[0]])
    return val, C, D, val_e, C_e


def reference(X, U, st, drop_variance=False):
    """Closed-form back-offs per field (``{row: β (N+1,)}``; terminal ``{row: β}``)."""
    Z = np.hstack([X[:N], U])
    J = g_jac(Z)
    A, B = np.empty((N, NX, NX)), np.empty((N, NX, NU))
    for k in range(N):
        fx, fu = JAC_F(X[k], U[k])
        A[k] = np.asarray(fx) + B_D @ J[k, :, :NX]
        B[k] = np.asarray(fu) + B_D @ J[k, :, NX:]
    AK = A + B @ st["K"][None]
    Q = B_D[None] @ g_cov(Z) @ B_D.T[None] + st["W"][None]
    Sigma = np.empty((N + 1, NX, NX))
    Sigma[0] = st["P0"]
    for k in range(N):
        Sigma[k + 1] = AK[k] @ Sigma[k] @ AK[k].T + Q[k]
    _, C, D, _, C_e = learned_h(X, U)
    zN = X[N:]
    out = {}
    for key, rows in EXPECTED.items():
        gam = gamma_from_probability(PROB[key])
        out[key] = {}
        for r, src in rows.items():
            if key.endswith("_e"):
                s2 = 0.0 if src is None or drop_variance else src[0](zN)[0, src[1], src[1]]
                c = C_e[r]
                out[key][r] = gam * np.sqrt(c @ Sigma[N] @ c + s2)
                continue
            beta = np.full(N + 1, np.nan)
            for k in range(1, N):
                s2 = 0.0 if src is None or drop_variance else src[0](Z[k:k + 1])[0, src[1],
                                                                                  src[1]]
                c = C[k, r] + D[k, r] @ st["K"]
                beta[k] = gam * np.sqrt(c @ Sigma[k] @ c + s2)
            out[key][r] = beta
    return Sigma, out


def qp_h_bounds(solver, X, U):
    """The QP's h bounds plus the h values at the iterate (NLP terms): ``lh, uh (N, 4)``
    (stage 0: NaN where acados v0.6 has no h there), ``lh_e, uh_e (2,)``."""
    val, _, _, val_e, _ = learned_h(X, U)
    out = {"lh": np.full((N, 4), np.nan), "uh": np.full((N, 4), np.nan)}
    for k in range(N):
        for side in ("l", "u"):
            gh = solver.get_from_qp_in(k, f"{side}g").ravel()
            if gh.size:
                out[f"{side}h"][k] = gh + val[k]
    for side in ("l", "u"):
        out[f"{side}h_e"] = solver.get_from_qp_in(N, f"{side}g").ravel() + val_e
    return out


def settings(rng):
    L = rng.standard_normal((NX, NX))
    return {"P0": 1e-3 * L @ L.T, "W": 1e-3 * np.diag(rng.uniform(0.5, 2.0, NX)),
            "K": 0.3 * rng.standard_normal((NU, NX))}


def check_instance(solver, X, U, st, backoffs, drop_variance=False):
    """Largest |QP bound − (nominal ± β)| per field, the controller's back-offs against
    the closed form, and the untouched entries (mean-only rows, infinite sides)."""
    _, beta = reference(X, U, st, drop_variance)
    got = qp_h_bounds(solver, X, U)
    errors = {}
    nominal = {"lh": LH, "uh": UH, "lh_e": LH_E, "uh_e": UH_E}
    for key, rows in EXPECTED.items():
        sign = 1.0 if key.startswith("l") else -1.0
        want = nominal[key].copy() if key.endswith("_e") else np.tile(nominal[key], (N, 1))
        for r in rows:
            if key.endswith("_e"):
                want[r] += sign * beta[key][r]
            else:
                want[1:, r] += sign * beta[key][r][1:N]
        g_ = got[key] if key.endswith("_e") else got[key][1:]
        w_ = want if key.endswith("_e") else want[1:]
        # entries that are not tightened hold the nominal bound; infinite sides (±1e10)
        # are not compared (acados v0.6 masks them in its QP), the layout test shows that
        # they are not tightened
        fin = np.abs(nominal[key]) < INFINITY
        errors[key] = float(np.max(np.abs(g_ - w_)[..., fin]))
        if not key.endswith("_e") and not np.isnan(got[key][0]).all():
            # stage 0 (PyPI acados: path h there too) is never tightened
            errors[f"{key} stage 0"] = float(np.max(np.abs(got[key][0] - nominal[key])[fin]))
        col = list(rows)
        b = backoffs[key]
        for j, r in enumerate(col):
            ref = beta[key][r]
            mine = b[j] if key.endswith("_e") else b[1:N, j]
            errors[f"{key} beta row {r}"] = float(np.max(np.abs(
                mine - (ref if key.endswith("_e") else ref[1:N]))))
    return errors, beta


def set_iterate(set_, rng):
    X0 = 0.5 * rng.standard_normal((N + 1, NX))
    U0 = 0.5 * rng.standard_normal((N, NU))
    for k in range(N + 1):
        set_(k, "x", X0[k])
    for k in range(N):
        set_(k, "u", U0[k])
    return X0, U0


def assert_small(errors):
    bad = {k: v for k, v in errors.items() if not v <= TOL}
    assert not bad, f"learned-constraint tightening differs from the closed form: {bad}"


def test_layout_merges_learned_rows(mpc):
    lay = mpc.tightening
    assert lay.field("lh").idx == (1, 2)
    assert lay.field("uh").idx == (0, 3, 1, 2)
    assert lay.field("lh_e").idx == (0,) and not lay.field("lh_e").learned
    assert lay.field("uh_e").idx == (1,)
    assert lay.field("uh").var_src == ((-1, -1), (-1, -1), (0, 0), (1, 0))
    assert lay.n_var == 2 * (N - 1) + 4 * (N - 1) + 1  # lh, uh, uh_e: stages × entries


@pytest.mark.parametrize("backend", ["c", "numpy"])
def test_qp_bounds_equal_the_closed_form(mpc, backend):
    rng = np.random.default_rng(5 + (backend == "c"))
    st = settings(rng)
    mpc.backend = backend
    mpc.set_initial_covariance(st["P0"])
    mpc.set_process_noise(st["W"])
    mpc.set_feedback_gain(st["K"])
    seed = 11 + (backend == "c")
    X0, U0 = set_iterate(mpc.set, np.random.default_rng(seed))
    mpc.preparation()
    mpc.feedback(raise_on_failure=False)
    # the same iterate again: the QP holds its own tightening (no shift applied twice;
    # and on the PyPI acados the QP read between the phases of the very first iteration has
    # no bound vectors yet: that acados fills them in its first feedback phase)
    X0, U0 = set_iterate(mpc.set, np.random.default_rng(seed))
    mpc.preparation()
    X, U = mpc.get_solution()
    np.testing.assert_array_equal(X, X0)
    errors, beta = check_instance(mpc.solver, X, U, st, mpc.get_backoffs())
    mpc.feedback(raise_on_failure=False)
    mpc.backend = "c"
    assert_small(errors)
    # the variance matters: with it dropped the closed form differs by far more than TOL
    _, beta0 = reference(X, U, st, drop_variance=True)
    assert np.nanmin(beta["uh"][2] - beta0["uh"][2]) > 1e-3
    assert beta["uh_e"][1] - beta0["uh_e"][1] > 1e-3


def test_batched_instances_equal_the_closed_form(batch):
    rng = np.random.default_rng(21)
    st = settings(rng)
    batch.set_process_noise(st["W"])
    batch.set_feedback_gain(st["K"])
    sts = []
    for i in range(2):
        s_i = dict(st, P0=settings(rng)["P0"])
        batch.set_initial_covariance(i, s_i["P0"])
        sts.append(s_i)
    for _ in range(2):  # a first round (PyPI acados: see test_qp_bounds_equal_the_...)
        for i in range(2):
            set_iterate(lambda k, f, v, i=i: batch.solvers[i].set(k, f, v),
                        np.random.default_rng(30 + i))
        batch.preparation()
        if _ == 0:
            batch.feedback(raise_on_failure=False)
    errors = {}
    for i in range(2):
        s = batch.solvers[i]
        X = np.array([s.get(k, "x") for k in range(N + 1)])
        U = np.array([s.get(k, "u") for k in range(N)])
        e, _ = check_instance(s, X, U, sts[i], batch.get_backoffs(i))
        errors.update({f"instance {i} {k}": v for k, v in e.items()})
    batch.feedback(raise_on_failure=False)
    assert_small(errors)


def test_one_model_call_per_iteration_gives_the_variance(mpc):
    calls = []
    for t in mpc.terms:
        if isinstance(t, LearnedConstraint):
            ev = t.model.evaluate

            def counting(z, *a, _ev=ev, _t=t, **kw):
                calls.append((_t, kw.get("covariance")))
                return _ev(z, *a, **kw)
            t.model.evaluate = counting
    try:
        mpc.preparation()
        mpc.feedback(raise_on_failure=False)
    finally:
        for t in mpc.terms:
            if isinstance(t, LearnedConstraint):
                del t.model.evaluate
    assert len(calls) == 3 and all(cov for _, cov in calls)


# ------------------------------------------------------------------ bad input
def test_bad_tighten_input(cache_dir):
    fd = FiniteDifferenceResidualModel(ell_a, input_dim=NZ, output_dim=1)
    with pytest.raises(TermError, match="predictive variance"):
        LearnedConstraint(fd, rows=[1], tighten=True)
    no_cov = CallableResidualModel(ell_a, ell_a_jac, input_dim=NZ, output_dim=1)
    with pytest.raises(TermError, match="predictive variance"):
        LearnedConstraint(no_cov, rows=[1], tighten=[True])
    ma = models()[0]
    with pytest.raises(TypeError, match="bool"):
        LearnedConstraint(ma, rows=[1], tighten="yes")
    with pytest.raises(TypeError, match="bool"):
        LearnedConstraint(ma, rows=[1], tighten=[1])
    with pytest.raises(TermError, match="initial stage"):
        LearnedConstraint(ma, rows=[0], stage="initial", tighten=True)
    mb = models()[1]
    with pytest.raises(ShapeError, match="one bool per row"):
        ZeroOrderGPMPC(ocp_("zo_learned_bad"), B_D, dyn_model(), cache_dir=cache_dir,
                       terms=[LearnedConstraint(mb, lower=-1.0, upper=1.0,
                                                tighten=[True, False, True])])
    with pytest.raises(TermError, match="ZeroOrderGPMPC"):
        ocp = ocp_("zo_learned_bad")
        ocp.zoro_description = None
        ResidualLearningMPC(ocp, B_D, dyn_model(), cache_dir=cache_dir,
                            terms=[LearnedConstraint(ma, rows=[1], tighten=True)])


# ------------------------------------------------------------------ a GPyTorch GP
def exact_gp(seed=3):
    """A single-output exact GP of the features ``(x_0, u_0)`` from 40 noisy samples of a
    smooth function, hand-set hyperparameters (float64)."""
    torch = pytest.importorskip("torch")
    gpytorch = pytest.importorskip("gpytorch")

    class GP(gpytorch.models.ExactGP):
        def __init__(self, x, y, lik):
            super().__init__(x, y, lik)
            self.mean_module = gpytorch.means.ConstantMean()
            self.covar_module = gpytorch.kernels.ScaleKernel(
                gpytorch.kernels.RBFKernel(ard_num_dims=2))

        def forward(self, x):
            return gpytorch.distributions.MultivariateNormal(self.mean_module(x),
                                                             self.covar_module(x))

    rng = np.random.default_rng(seed)
    x = rng.uniform(-1.5, 1.5, (40, 2))
    y = np.sin(2.0 * x[:, 0]) * np.cos(x[:, 1]) + 0.05 * rng.standard_normal(40)
    lik = gpytorch.likelihoods.GaussianLikelihood().double()
    gp = GP(torch.from_numpy(x), torch.from_numpy(y), lik).double()
    gp.covar_module.base_kernel.lengthscale = torch.tensor([[0.7, 0.9]], dtype=torch.float64)
    gp.covar_module.outputscale = torch.tensor(0.8, dtype=torch.float64)
    lik.noise = torch.tensor(0.05**2, dtype=torch.float64)
    gp.eval()
    lik.eval()
    return gp, lik


def gpytorch_reference(gp, Z):
    """GPyTorch's own posterior at the features ``(x_0, u_0)`` of ``Z (M, nz)``: mean
    Jacobian w.r.t. ``z`` ``(M, nz)`` by autograd, latent variance ``(M,)``."""
    import gpytorch
    import torch

    f = torch.tensor(Z[:, [0, NX]], requires_grad=True)
    with gpytorch.settings.fast_pred_var(False), gpytorch.settings.max_cholesky_size(10**6):
        post = gp(f)
        grad, = torch.autograd.grad(post.mean.sum(), f)
        var = gp(f.detach()).variance.detach().numpy()
    J = np.zeros((Z.shape[0], NZ))
    J[:, 0], J[:, NX] = grad[:, 0].numpy(), grad[:, 1].numpy()
    return J, var


@pytest.mark.parametrize(("backend", "approx"), [("c", None), ("numpy", None), ("c", "sor")])
def test_gpytorch_gp_constraint_equals_the_closed_form(cache_dir, backend, approx):
    """Exact GP: mean Jacobian and variance from GPyTorch itself; inducing points (subset
    of regressors, 10 points): from the model's own evaluation (its approximation)."""
    from l4acados.models import FeatureSelector, GPyTorchResidualModel, SubsetOfRegressors

    gp, lik = exact_gp()
    model = GPyTorchResidualModel(gp, lik, feature_selector=FeatureSelector([0, NX], nz=NZ),
                                  approximation=None if approx is None else
                                  SubsetOfRegressors(num_inducing=10))
    mpc = ZeroOrderGPMPC(ocp_("zo_learned_gp", idx_uh=(0,)), B_D, dyn_model(),
                         terms=[LearnedConstraint(model, lower=-0.8, upper=0.9,
                                                  tighten=True)],
                         probability={k: PROB[k] for k in ("lh", "uh", "lh_e")},
                         cache_dir=cache_dir, backend=backend)
    rng = np.random.default_rng(8)
    st = settings(rng)
    mpc.set_initial_covariance(st["P0"])
    mpc.set_process_noise(st["W"])
    mpc.set_feedback_gain(st["K"])
    calls = []
    ev = model.evaluate

    def counting(z, *a, **kw):
        calls.append(kw.get("covariance"))
        return ev(z, *a, **kw)

    model.evaluate = counting
    for _ in range(2):  # a first round (PyPI acados: see test_qp_bounds_equal_the_...)
        X0, _U0 = set_iterate(mpc.set, np.random.default_rng(4))
        mpc.preparation()
        if _ == 0:
            mpc.feedback(raise_on_failure=False)
    X, U = mpc.get_solution()
    # the mean, Jacobian and variance of one call per iteration, on all its stages
    assert calls == [True, True]
    Z = np.hstack([X[:N], U])
    A, B = np.empty((N, NX, NX)), np.empty((N, NX, NU))
    J = g_jac(Z)
    for k in range(N):
        fx, fu = JAC_F(X[k], U[k])
        A[k] = np.asarray(fx) + B_D @ J[k, :, :NX]
        B[k] = np.asarray(fu) + B_D @ J[k, :, NX:]
    AK = A + B @ st["K"][None]
    Q = B_D[None] @ g_cov(Z) @ B_D.T[None] + st["W"][None]
    Sigma = [st["P0"]]
    for k in range(N):
        Sigma.append(AK[k] @ Sigma[k] @ AK[k].T + Q[k])
    if approx is None:
        Lgp, var = gpytorch_reference(gp, Z)
    else:
        own = ev(Z, jacobian=True, covariance=True)
        Lgp, var = own.jacobian[:, 0], own.covariance[:, 0, 0]
    lo, up = gamma_from_probability(PROB["lh"]), gamma_from_probability(PROB["uh"])
    b = mpc.get_backoffs()
    lay = mpc.tightening
    jl, ju = lay.field("lh").idx.index(2), lay.field("uh").idx.index(2)
    value = model.evaluate(Z, jacobian=False).value[:, 0]
    for k in range(1, N):
        c = Lgp[k, :NX] + Lgp[k, NX:] @ st["K"]
        s = np.sqrt(c @ Sigma[k] @ c + var[k])
        assert abs(b["lh"][k, jl] - lo * s) < TOL and abs(b["uh"][k, ju] - up * s) < TOL
        # the QP's bounds on row 2 (appended): nominal ± β, minus the GP mean at the iterate
        qlo = mpc.solver.get_from_qp_in(k, "lg").ravel()[2] + value[k]
        qup = mpc.solver.get_from_qp_in(k, "ug").ravel()[2] + value[k]
        assert abs(qlo - (-0.8 + lo * s)) < TOL and abs(qup - (0.9 - up * s)) < TOL
        assert var[k] > 1e-4  # the GP's variance is part of it
    mpc.feedback(raise_on_failure=False)


def test_fixed_covariance_update_asks_for_the_variance_once_per_solve(cache_dir):
    """``covariance_update="fixed"`` with SQP: the learned model gives its covariance in the
    first iteration of a solve only, and the back-offs of that iteration are kept."""
    ma, mb, me = models()
    ocp = ocp_("zo_learned_con")
    ocp.solver_options.nlp_solver_type = "SQP"
    ocp.solver_options.nlp_solver_max_iter = 4
    ocp.solver_options.tol = 1e-12  # run the 4 iterations
    mpc = ZeroOrderGPMPC(ocp, B_D, dyn_model(), probability=PROB, cache_dir=cache_dir,
                         covariance_update="fixed",
                         terms=[LearnedConstraint(ma, rows=[1], tighten=True),
                                LearnedConstraint(mb, lower=[-3.0, -INFINITY],
                                                  upper=[3.0, 2.0], tighten=[True, False]),
                                LearnedConstraint(me, stage="terminal", upper=2.5,
                                                  tighten=True)])
    calls = []
    ev = mb.evaluate

    def counting(z, *a, **kw):
        calls.append(bool(kw.get("covariance")))
        return ev(z, *a, **kw)

    mb.evaluate = counting
    set_iterate(mpc.set, np.random.default_rng(2))
    mpc.solve(raise_on_failure=False)
    assert len(calls) >= 2 and calls[0] and not any(calls[1:]), calls
    assert mpc.covariance_updates == 1
