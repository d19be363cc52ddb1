r"""The benchmark problem of the paper's Sec. III-E: a double integrator with an MLP residual.

State ``x = (s, v)`` (position, velocity, ``nx = 2``), input ``u = a`` (``nu = 1``).
The continuous dynamics carry a learned acceleration term

.. math:: \dot s = v, \qquad \dot v = u + \mathrm{NN}(x),

with :math:`\mathrm{NN}: \mathbb{R}^2 \to \mathbb{R}` a multi-layer perceptron of
``hidden_layers`` hidden layers of 512 neurons (tanh),

.. math:: \mathrm{NN}(x) = W_o\, h_L + b_o,\quad h_{i+1} = \tanh(W_i h_i + b_i),\quad
   h_0 = W_{in} x + b_{in},

whose weights and biases are **all zero**: :math:`\mathrm{NN} \equiv 0` and
:math:`\partial \mathrm{NN}/\partial x \equiv 0`, so the MPC solution does not depend on
the network while its evaluation cost grows with the number of layers (dense products cost
the same whatever the numbers are, for eager kernels; compiled code that folds constant
weights need not: ``weights="random"`` gives every tool the same fixed random network, the
plant stays the nominal Euler step, and the tools still solve one and the same problem).

Discretization: one explicit Euler step (acados ERK, one stage) of length
:math:`\Delta t = T_f / N`, :math:`T_f = 1\,\mathrm{s}`:

.. math:: x_{k+1} = F(x_k, u_k) + \Delta t\, b\, \mathrm{NN}(x_k),\quad
   F(x, u) = x + \Delta t\, (v, u),\quad b = (0, 1)^\top.

Hence the residual-model form of l4acados: ``g(z) = NN(x)`` on the features ``x`` of
``z = (x, u)``, ``B_d = Δt b`` of shape ``(2, 1)``; L4CasADi puts ``NN`` into the CasADi
right-hand side instead. Both are the same discrete problem.

OCP (SQP-RTI, Gauss-Newton, the same QP solver for every tool):

.. math:: \min \sum_{k=0}^{N-1} (s_k - r_k)^2 + \rho\, u_k^2 \quad
   \text{s.t. } x_0 = \bar x_0,\ |u_k| \le 10,

reference :math:`r_k = \sin(2\pi t_k + \pi/2)` on the moving grid of the closed loop, and a
small input weight :math:`\rho` so that every QP has a unique solution (the paper's setup has
:math:`\rho = 0`; with it, tools could legitimately return different minimizers).
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from l4acados import acados_template
from l4acados._compat import set_horizon

__all__ = ["DoubleIntegratorProblem", "ZeroMLP", "double_integrator_ocp", "residual_map"]

NX, NU = 2, 1
#: where the network output enters the continuous dynamics (acceleration)
B_CONT = np.array([[0.0], [1.0]])


def _torch():
    import torch

    return torch


def ZeroMLP(hidden_layers: int, hidden_size: int = 512, n_inputs: int = NX,  # noqa: N802
            n_outputs: int = 1, *, weights: str = "zero"):
    """The benchmark MLP ``(batch, n_inputs) -> (batch, n_outputs)``, all weights zero.

    A plain ``torch.nn.Sequential`` (input layer, ``hidden_layers`` × (Linear, tanh),
    output layer), in ``eval()`` mode, float32 like a freshly built module.
    ``weights="random"``: the same network with fixed pseudo-random weights (numpy seed 0,
    normal with standard deviation ``0.5 / sqrt(fan_in)``, output layer scaled by 0.1), the
    same for every call, so that tools whose compiled code exploits zero weights are timed
    on a network that computes something.
    """
    if weights not in ("zero", "random"):
        raise ValueError(f"weights: expected 'zero' or 'random', got {weights!r}")
    torch = _torch()
    if hidden_layers < 1:
        raise ValueError(f"hidden_layers: expected >= 1, got {hidden_layers}")
    layers: list = [torch.nn.Linear(n_inputs, hidden_size)]
    for _ in range(hidden_layers):
        layers += [torch.nn.Linear(hidden_size, hidden_size), torch.nn.Tanh()]
    layers.append(torch.nn.Linear(hidden_size, n_outputs))
    net = torch.nn.Sequential(*layers)
    rng = np.random.default_rng(0)
    with torch.no_grad():
        for i, p in enumerate(net.parameters()):
            if weights == "zero":
                p.zero_()
                continue
            fan_in = p.shape[1] if p.ndim == 2 else p.shape[0]
            gain = 0.1 if i >= len(list(net.parameters())) - 2 else 1.0
            p.copy_(torch.from_numpy(gain * 0.5 / np.sqrt(fan_in)
                                     * rng.standard_normal(tuple(p.shape))))
    net.eval()
    for p in net.parameters():
        p.requires_grad_(False)
    return net


@dataclass(frozen=True)
class DoubleIntegratorProblem:
    """Everything that defines one benchmark instance (all tools share it)."""

    N: int
    tf: float = 1.0
    u_max: float = 10.0
    input_weight: float = 1e-3
    qp_solver: str = "FULL_CONDENSING_HPIPM"
    x_init: tuple[float, float] = (1.0, 0.0)
    #: the network's weights, ``"zero"`` (the paper's setup) or ``"random"`` (see ZeroMLP)
    weights: str = "zero"

    @property
    def dt(self) -> float:
        return self.tf / self.N

    def reference(self, step: int) -> np.ndarray:
        """``(N,)`` position reference of closed-loop step ``step`` for stages ``0..N-1``."""
        t = (step + np.arange(self.N)) * self.dt
        return np.sin(2.0 * np.pi * t + np.pi / 2.0)

    def plant(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The simulated system: the same Euler step (the network is zero)."""
        return np.array([x[0] + self.dt * x[1], x[1] + self.dt * float(u[0])])

    @property
    def B_d(self) -> np.ndarray:
        """``(nx, ng) = (2, 1)``: the residual's map onto the discrete state, ``Δt b``."""
        return self.dt * B_CONT


def residual_map(problem: DoubleIntegratorProblem) -> np.ndarray:
    """``B_d`` of the residual form (see module docstring)."""
    return problem.B_d


def double_integrator_ocp(problem: DoubleIntegratorProblem, *, name: str,
                          learned: object | None = None,
                          external_lib: tuple[str, str] | None = None, symbolics: str = "SX"):
    """The benchmark ``AcadosOcp``.

    ``learned``, if given, is a CasADi-callable network ``(1, 2) -> (1, 1)`` (e.g. an
    ``l4casadi.L4CasADi``) placed into the right-hand side, ``ẋ = (v, u) + b NN(x)``;
    ``external_lib = (dir, name)`` is the shared library the generated solver links.
    Without ``learned``: the nominal problem ``ẋ = (v, u)`` (the residual comes from
    l4acados).
    """
    at = acados_template()
    sym = ca.MX if (learned is not None or symbolics == "MX") else ca.SX
    x = sym.sym("x", NX)
    u = sym.sym("u", NU)
    xdot = sym.sym("xdot", NX)
    f = ca.vertcat(x[1], u[0])
    if learned is not None:
        f = f + ca.DM(B_CONT) @ learned(x.T)
    model = at.AcadosModel()
    model.name = name
    model.x, model.u, model.xdot = x, u, xdot
    model.f_expl_expr = f
    model.f_impl_expr = xdot - f

    ocp = at.AcadosOcp()
    ocp.model = model
    set_horizon(ocp, problem.N)
    ocp.cost.cost_type = "LINEAR_LS"
    ocp.cost.cost_type_e = "LINEAR_LS"
    ocp.cost.W = np.diag([1.0, problem.input_weight])
    ocp.cost.Vx = np.array([[1.0, 0.0], [0.0, 0.0]])
    ocp.cost.Vu = np.array([[0.0], [1.0]])
    ocp.cost.yref = np.zeros(2)
    ocp.cost.W_e = np.zeros((1, 1))
    ocp.cost.Vx_e = np.array([[1.0, 0.0]])
    ocp.cost.yref_e = np.zeros(1)
    ocp.constraints.lbu = np.array([-problem.u_max])
    ocp.constraints.ubu = np.array([problem.u_max])
    ocp.constraints.idxbu = np.array([0])
    ocp.constraints.x0 = np.asarray(problem.x_init, dtype=float)
    so = ocp.solver_options
    so.tf = problem.tf
    so.qp_solver = problem.qp_solver
    so.hessian_approx = "GAUSS_NEWTON"
    so.integrator_type = "ERK"
    so.sim_method_num_stages = 1  # explicit Euler: the network is evaluated once per stage
    so.sim_method_num_steps = 1
    so.nlp_solver_type = "SQP_RTI"
    so.nlp_solver_max_iter = 1
    so.qp_solver_iter_max = 100
    if external_lib is not None:
        so.model_external_shared_lib_dir = str(external_lib[0])
        so.model_external_shared_lib_name = str(external_lib[1])
    return ocp
