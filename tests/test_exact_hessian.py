"""hessian_approx="EXACT" with a learned dynamics residual is exactly acados (issue 19).

Plain ``AcadosOcpSolver`` with DISCRETE dynamics ``RK4(f) + B_d g(z)``, ``g`` written in
CasADi, against ``ResidualLearningMPC`` on the nominal ERK model with ``g`` as a residual
model, both with ``hessian_approx="EXACT"``: an analytic ``g`` (``CallableResidualModel``
with its analytic Jacobian and Hessian) and a small tanh MLP on selected inputs
(``PyTorchResidualModel``, traced Hessian), on a damped pendulum-like plant (the cart-pole's
exact Hessian is indefinite: HPIPM fails without regularization, and with it SQP needs
50-100 linearly converging iterations, whose count round-off decides), input and state
bounds active. SQP at tol 1e-10 and SQP-RTI over a
few closed-loop steps: the same status and iteration counts, X, U, pi and lam equal to
1e-8. With ``exact_hess_dyn = 0`` acados drops the dynamics' curvature and so do we (the
model is not asked for a Hessian). The external linearization with EXACT is refused.
The plain references are built with acados' ctypes interface (the same C solver, a fifth
of the Cython build time).
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from _exact_problems import FMAX, TF, X0, N, f_nominal, plant_ocp
from _pair import solve_both
from l4acados import ResidualLearningMPC
from l4acados.build import build_ocp_solver
from l4acados.errors import UnsupportedOcpError
from l4acados.models import CallableResidualModel
from l4acados.transform import erk_step

ATOL = 1e-8
STEPS = 3
B_RES = np.eye(2)

# --- the damped pendulum-like plant of _exact_problems (x = (p, v), u = F) and the
# analytic residual g(z), z = (p, v, F), with curvature in every input ---------------------
A1, A2, A3 = 0.06, 0.04, 0.05


def g_casadi(z):
    p, v, F = z[0], z[1], z[2]
    return ca.vertcat(A1 * v * ca.sin(p) + A2 * v ** 2, A3 * F * ca.cos(p) - A2 * p ** 2)


def g_numpy(z):
    p, v, F = z[:, 0], z[:, 1], z[:, 2]
    return np.stack([A1 * v * np.sin(p) + A2 * v ** 2, A3 * F * np.cos(p) - A2 * p ** 2], 1)


def g_jac(z):
    p, v, F = z[:, 0], z[:, 1], z[:, 2]
    J = np.zeros((z.shape[0], 2, 3))
    J[:, 0, 0] = A1 * v * np.cos(p)
    J[:, 0, 1] = A1 * np.sin(p) + 2 * A2 * v
    J[:, 1, 0] = -A3 * F * np.sin(p) - 2 * A2 * p
    J[:, 1, 2] = A3 * np.cos(p)
    return J


def g_hess(z):
    p, v, F = z[:, 0], z[:, 1], z[:, 2]
    H = np.zeros((z.shape[0], 2, 3, 3))
    H[:, 0, 0, 0] = -A1 * v * np.sin(p)
    H[:, 0, 0, 1] = H[:, 0, 1, 0] = A1 * np.cos(p)
    H[:, 0, 1, 1] = 2 * A2
    H[:, 1, 0, 0] = -A3 * F * np.cos(p) - 2 * A2
    H[:, 1, 0, 2] = H[:, 1, 2, 0] = -A3 * np.sin(p)
    return H


# --- a small MLP (p, v, F) -> 2 on the selected inputs (v, p, F), the same weights in CasADi
# and torch ----------------------------------------------------------------------------------
_rng = np.random.default_rng(7)
W1, b1 = 0.8 * _rng.standard_normal((8, 3)), 0.3 * _rng.standard_normal(8)
W2, b2 = 0.015 * _rng.standard_normal((2, 8)), 0.01 * _rng.standard_normal(2)
MLP_IDX = [1, 0, 2]


def mlp_casadi(z):
    f = ca.vertcat(*[z[i] for i in MLP_IDX])
    return ca.mtimes(ca.DM(W2), ca.tanh(ca.mtimes(ca.DM(W1), f) + ca.DM(b1))) + ca.DM(b2)


def mlp_numpy(z):
    return W2 @ np.tanh(W1 @ z[MLP_IDX] + b1) + b2


def mlp_model():
    torch = pytest.importorskip("torch")
    from l4acados.models import FeatureSelector, PyTorchResidualModel

    net = torch.nn.Sequential(torch.nn.Linear(3, 8), torch.nn.Tanh(), torch.nn.Linear(8, 2))
    net = net.double()
    with torch.no_grad():
        net[0].weight.copy_(torch.from_numpy(W1))
        net[0].bias.copy_(torch.from_numpy(b1))
        net[2].weight.copy_(torch.from_numpy(W2))
        net[2].bias.copy_(torch.from_numpy(b2))
    return PyTorchResidualModel(net, feature_selector=FeatureSelector.from_indices(MLP_IDX, 3))


class CountingModel(CallableResidualModel):
    """The analytic residual, counting the Hessian requests."""

    def __init__(self):
        self.hessian_calls = 0

        def hess(z):
            self.hessian_calls += 1
            return g_hess(z)

        super().__init__(g_numpy, g_jac, hessian=hess, input_dim=3, output_dim=2)


RESIDUALS = {"analytic": (g_casadi, CountingModel), "mlp": (mlp_casadi, mlp_model)}


def _ocp(typ: str, name: str, exact_hess_dyn: int = 1, regularize: str | None = None):
    """The plant of ``_exact_problems.plant_ocp`` with a linear least-squares cost."""
    ocp = plant_ocp(typ, name, regularize=regularize)
    ocp.cost.cost_type = ocp.cost.cost_type_e = "LINEAR_LS"
    ocp.cost.Vx = np.vstack([np.eye(2), np.zeros((1, 2))])
    ocp.cost.Vu = np.array([[0.0], [0.0], [1.0]])
    ocp.cost.Vx_e = np.eye(2)
    ocp.cost.W, ocp.cost.W_e = np.diag([10.0, 1.0, 0.1]), np.diag([10.0, 1.0])
    ocp.cost.yref, ocp.cost.yref_e = np.zeros(3), np.zeros(2)
    ocp.solver_options.exact_hess_dyn = exact_hess_dyn
    return ocp


def reference_ocp(typ: str, residual: str, **kw):
    """Plain acados: DISCRETE RK4 of the nominal ODE plus B_d g(z), g in CasADi."""
    ocp = _ocp(typ, f"exh_ref_{residual}_{typ}_{kw.get('exact_hess_dyn', 1)}"
               f"{kw.get('regularize') or ''}".lower(), **kw)
    m = ocp.model
    p0 = ca.SX.sym("p", 0)
    fc = ca.Function("fc", [m.x, m.u, p0], [m.f_expl_expr])
    g = RESIDUALS[residual][0](ca.vertcat(m.x, m.u))
    m.disc_dyn_expr = erk_step(fc, m.x, m.u, p0, TF / N, 4, 1) + ca.mtimes(ca.DM(B_RES), g)
    m.f_expl_expr = m.f_impl_expr = m.xdot = None
    ocp.solver_options.integrator_type = "DISCRETE"
    return ocp


def ours_ocp(typ: str, residual: str, **kw):
    """The OCP our controller gets. Its built solver depends on neither the residual (a
    parameter) nor ``typ`` (our SQP loop runs acados' SQP-RTI): one name, one build."""
    return _ocp(typ, f"exh_our_{kw.get('exact_hess_dyn', 1)}{kw.get('regularize') or ''}"
                .lower(), **kw)


_X, _U = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
_F = ca.Function("F", [_X, _U], [erk_step(
    ca.Function("f", [_X, _U, ca.SX.sym("p", 0)], [f_nominal(_X, _U)]), _X, _U,
    ca.SX.sym("p", 0), TF / N, 4, 1)])


def true_step(x, u, residual):
    z = np.concatenate([x, u])
    g = g_numpy(z[None])[0] if residual == "analytic" else mlp_numpy(z)
    return np.asarray(_F(x, u)).ravel() + B_RES @ g


def _pair(typ, residual, **kw):
    ref = build_ocp_solver(reference_ocp(typ, residual, **kw), use_cython=False)[0]
    model = RESIDUALS[residual][1]()
    mpc = ResidualLearningMPC(ours_ocp(typ, residual, **kw), B=B_RES, residual_model=model)
    return ref, mpc, model


def _set_tol(s, tol):
    for f in ("tol_stat", "tol_eq", "tol_ineq", "tol_comp"):
        s.options_set(f, tol)


def _compare(ref, mpc, residual, typ):
    x = X0.copy()
    iters = []
    for step in range(STEPS):
        status_ref, status = solve_both(ref, mpc, x)
        assert status == status_ref, f"step {step}"
        if typ == "SQP":
            assert status == 0
            assert mpc.get_stats()["sqp_iter"] == ref.get_stats("sqp_iter"), f"step {step}"
            iters.append(ref.get_stats("sqp_iter"))
        for field_, stages in (("x", N + 1), ("u", N), ("pi", N), ("lam", N + 1)):
            for k in range(stages):  # lam has another size on stages 0 and N
                np.testing.assert_allclose(mpc.get(k, field_), ref.get(k, field_), rtol=0,
                                           atol=ATOL, err_msg=f"{field_}[{k}] at step {step}")
        U = np.array([ref.get(k, "u") for k in range(N)])
        if step == 0 and typ == "SQP":
            assert np.isclose(np.abs(U).max(), FMAX, atol=1e-6)  # the input bound is active
            X = np.array([ref.get(k, "x") for k in range(N + 1)])
            assert np.isclose(np.abs(X[:, 1]).max(), 0.9, atol=1e-6)  # so is the v bound
        x = true_step(x, U[0], residual)
    return iters


@pytest.mark.parametrize("residual", list(RESIDUALS))
def test_exact_sqp_equals_acados(residual):
    ref, mpc, _ = _pair("SQP", residual)
    _set_tol(ref, 1e-10)
    _set_tol(mpc, 1e-10)
    iters = _compare(ref, mpc, residual, "SQP")
    assert all(i >= 2 for i in iters)


@pytest.mark.parametrize("residual", list(RESIDUALS))
def test_exact_sqp_rti_equals_acados(residual):
    ref, mpc, _ = _pair("SQP_RTI", residual)
    _compare(ref, mpc, residual, "SQP_RTI")


def test_exact_other_regularization_equals_acados():
    """regularize_method passes through: acados regularizes the same Hessian."""
    ref, mpc, _ = _pair("SQP", "analytic", regularize="PROJECT")
    _set_tol(ref, 1e-10)
    _set_tol(mpc, 1e-10)
    _compare(ref, mpc, "analytic", "SQP")


def test_exact_hess_dyn_off_as_acados_and_no_hessian_computed():
    ref, mpc, model = _pair("SQP", "analytic", exact_hess_dyn=0)
    _set_tol(ref, 1e-10)
    _set_tol(mpc, 1e-10)
    _compare(ref, mpc, "analytic", "SQP")
    assert model.hessian_calls == 0


def test_curvature_matters_here():
    """Without the residual's curvature (exact_hess_dyn on in acados, the residual's Hessian
    dropped) the SQP iterates differ: the test problems above are not blind to it."""
    ref = build_ocp_solver(reference_ocp("SQP", "analytic"), use_cython=False)[0]
    mpc = ResidualLearningMPC(ours_ocp("SQP", "analytic", exact_hess_dyn=0), B=B_RES,
                              residual_model=CountingModel())
    for s in (ref, mpc):
        _set_tol(s, 1e-10)
        s.set(0, "lbx", X0)
        s.set(0, "ubx", X0)
    ref.solve()
    mpc.solve(raise_on_failure=False)
    pi = np.array([mpc.get(k, "pi") for k in range(N)])
    pi_ref = np.array([ref.get(k, "pi") for k in range(N)])
    # the optimum is the same, the path to it is not
    assert mpc.get_stats()["sqp_iter"] != ref.get_stats("sqp_iter") or \
        np.abs(pi - pi_ref).max() > 1e-6


def test_external_linearization_with_exact_is_refused():
    ocp = ours_ocp("SQP", "analytic")
    with pytest.raises(UnsupportedOcpError, match="EXACT"):
        ResidualLearningMPC(ocp, B=B_RES, residual_model=CountingModel(),
                            linearization="external")
