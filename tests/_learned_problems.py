"""Learned functions, written twice (numpy/torch models for l4acados, CasADi for plain
acados), and a small SQP-RTI driver of the term protocol (transform, bind, inputs,
evaluate once per model, pack, set p, solve) for the learned-term tests."""

from __future__ import annotations

import casadi as ca
import numpy as np
import torch

from l4acados._compat import horizon
from l4acados.build import build_ocp_solver
from l4acados.models import CallableResidualModel, PyTorchResidualModel
from l4acados.terms import ParameterBuilder, split_rows
from l4acados.transform import transform_ocp

NX, NU = 4, 1


# ------------------------------------------------------------------ analytic functions
def ell_path_np(z):
    th, v, w, F = z[:, 1], z[:, 2], z[:, 3], z[:, 4]
    return np.stack([0.3 * np.sin(th) * w + 0.05 * F, 0.2 * v**2 - 0.02 * np.cos(th) * F], 1)


def ell_path_jac(z):
    th, v, w, F = z[:, 1], z[:, 2], z[:, 3], z[:, 4]
    J = np.zeros((z.shape[0], 2, 5))
    J[:, 0, 1] = 0.3 * np.cos(th) * w
    J[:, 0, 3] = 0.3 * np.sin(th)
    J[:, 0, 4] = 0.05
    J[:, 1, 1] = 0.02 * np.sin(th) * F
    J[:, 1, 2] = 0.4 * v
    J[:, 1, 4] = -0.02 * np.cos(th)
    return J


def ell_path_ca(x, u):
    th, v, w, F = x[1], x[2], x[3], u[0]
    return ca.vertcat(0.3 * ca.sin(th) * w + 0.05 * F, 0.2 * v**2 - 0.02 * ca.cos(th) * F)


def path_model(rows=(0, 1)):
    """ℓ(z) (2 outputs) or some of its outputs."""
    r = list(rows)
    return CallableResidualModel(lambda z: ell_path_np(z)[:, r],
                                 lambda z: ell_path_jac(z)[:, r], input_dim=5,
                                 output_dim=len(r))


def ell_term_np(x):
    return np.stack([0.5 * np.sin(x[:, 1]) * x[:, 2] + 0.1 * x[:, 0] ** 2], 1)


def ell_term_jac(x):
    J = np.zeros((x.shape[0], 1, 4))
    J[:, 0, 0] = 0.2 * x[:, 0]
    J[:, 0, 1] = 0.5 * np.cos(x[:, 1]) * x[:, 2]
    J[:, 0, 2] = 0.5 * np.sin(x[:, 1])
    return J


def ell_term_ca(x):
    return 0.5 * ca.sin(x[1]) * x[2] + 0.1 * x[0] ** 2


def terminal_model():
    return CallableResidualModel(ell_term_np, ell_term_jac, input_dim=4, output_dim=1)


# ------------------------------------------------------------------ a small MLP, twice
def mlp(d_in, d_out, seed, scale=0.3):
    torch.manual_seed(seed)
    net = torch.nn.Sequential(torch.nn.Linear(d_in, 8), torch.nn.Tanh(),
                              torch.nn.Linear(8, d_out)).double()
    with torch.no_grad():
        for p in net.parameters():
            p.mul_(scale)
    return net


def mlp_ca(net, z):
    W1, b1 = (net[0].weight.detach().numpy(), net[0].bias.detach().numpy())
    W2, b2 = (net[2].weight.detach().numpy(), net[2].bias.detach().numpy())
    return ca.mtimes(ca.DM(W2), ca.tanh(ca.mtimes(ca.DM(W1), z) + ca.DM(b1))) + ca.DM(b2)


def mlp_model(net):
    return PyTorchResidualModel(net)


def add_rows(expr, rows, ell):
    """``expr + S ell`` written by hand (the reference)."""
    out = [expr[i] for i in range(expr.shape[0])]
    for j, r in enumerate(rows):
        out[r] = out[r] + ell[j]
    return ca.vertcat(*out)


# ------------------------------------------------------------------ the driver
class TermDriver:
    """SQP-RTI iterations of a nominal OCP with learned terms, through the term protocol."""

    def __init__(self, ocp, terms, *, use_cython=False):
        new, layout, _ = transform_ocp(ocp, None, 0, "embedded")
        builder = ParameterBuilder(new.model.x, layout.np_total)
        for t in terms:
            t.transform(new, builder)
        self.layout = builder.layout()
        for t in terms:
            t.bind(self.layout)
        p0 = new.model.p
        syms = ([] if isinstance(p0, list) or p0.numel() == 0 else [p0]) + builder.symbols()
        new.model.p = ca.vertcat(*syms)
        pv = np.zeros(self.layout.np_total)
        pv[:layout.np_total] = np.asarray(new.parameter_values, dtype=float).ravel()
        new.parameter_values = pv
        new.dims.np = self.layout.np_total
        self.ocp = new
        self.solver, _ = build_ocp_solver(new, use_cython=use_cython)
        self.terms = list(terms)
        self.N = horizon(new)
        self.p_user = pv[:layout.np_total].copy()
        self.calls = 0

    def iterate(self):
        s, N = self.solver, self.N
        X = np.array([s.get(k, "x") for k in range(N + 1)])[None]
        U = np.array([s.get(k, "u") for k in range(N)])[None]
        P = np.zeros((1, N + 1, self.layout.np_total))
        P[..., :self.p_user.size] = self.p_user
        by_model: dict[int, list] = {}
        for t in self.terms:
            by_model.setdefault(id(t.model), []).append(t)
        for group in by_model.values():
            inputs = [t.inputs(X, U) for t in group]
            ev = group[0].model.evaluate(np.concatenate(inputs), jacobian=True)
            self.calls += 1
            for t, inp, sl in zip(group, inputs, split_rows([len(i) for i in inputs]),
                                  strict=True):
                jac = None if ev.jacobian is None else ev.jacobian[sl]
                t.pack(P, X, U, inp, type(ev)(ev.value[sl], jac))
        for k in range(N + 1):
            s.set(k, "p", P[0, k])
        return s.solve()


def set_x0(solver, x0):
    solver.set(0, "lbx", x0)
    solver.set(0, "ubx", x0)


def init(solver, N, x0):
    for k in range(N + 1):
        solver.set(k, "x", x0)
    for k in range(N):
        solver.set(k, "u", np.zeros(NU))


def iterate_of(solver, N):
    """X, U, pi, lam of a solver's current iterate."""
    X = np.array([solver.get(k, "x") for k in range(N + 1)])
    U = np.array([solver.get(k, "u") for k in range(N)])
    pi = np.concatenate([solver.get(k, "pi") for k in range(N)])
    lam = np.concatenate([solver.get(k, "lam") for k in range(N + 1)])
    return X, U, pi, lam
