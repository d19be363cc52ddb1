r"""The swing-up: a cart-pole from hanging (:math:`\theta = \pi`) to upright, ``|F| <= 10``.

Stage cost (acados' least squares, scaled by the step :math:`\Delta t = 0.05` s)

.. math:: \ell(x, u) = \tfrac12\,(x^\top Q x + u^\top R u),\quad Q = \mathrm{diag}(5, 20,
   0.1, 0.1),\ R = 0.02,

terminal cost :math:`\tfrac12 x^\top Q x` (short and long horizon alone) or the learned
value :math:`V_\theta(x) = \tfrac12\lVert r_\theta(x)\rVert^2` (a ``NONLINEAR_LS`` terminal
cost whose ``k`` rows are the network's outputs, added by
:class:`~l4acados.learned.LearnedCost`; Gauss-Newton curvature :math:`\hat L^\top \hat L`).
A horizon of 0.5 s (``N = 10``) is too short to pump energy into the pole with this force;
2 s (``N = 40``) swings it up.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from l4acados.examples.pendulum.model import CartPoleParameters, cartpole_ocp

PAR = CartPoleParameters()
DT = 0.05
FMAX = 10.0
Q = np.diag([5.0, 20.0, 0.1, 0.1])
R = np.diag([0.02])
X_HANGING = np.array([0.0, np.pi, 0.0, 0.0])


def swingup_ocp(N: int, *, learned_rows: int = 0, name: str | None = None):
    """The swing-up OCP over ``N`` steps of ``DT``, solved by SQP to 1e-6.

    ``learned_rows = k > 0``: the terminal cost is ``NONLINEAR_LS`` on ``k`` rows that are
    zero in the OCP (``W_e = I``), to be filled by a learned terminal term; ``0``: the
    quadratic terminal cost ``½ xᵀ Q x``.
    """
    ocp = cartpole_ocp(PAR, N=N, tf=N * DT, fmax=FMAX, nlp_solver_type="SQP",
                       name=name or f"swingup_{N}_{learned_rows}",
                       with_nonlinear_constraint=False)
    ocp.cost.W = np.block([[Q, np.zeros((4, 1))], [np.zeros((1, 4)), R]])
    if learned_rows:
        x = ocp.model.x
        ocp.cost.cost_type_e = "NONLINEAR_LS"
        ocp.model.cost_y_expr_e = ca.SX.zeros(learned_rows, 1) + 0 * x[0]
        ocp.cost.W_e = np.eye(learned_rows)
        ocp.cost.yref_e = np.zeros(learned_rows)
    else:
        ocp.cost.W_e = Q
    ocp.constraints.x0 = X_HANGING.copy()
    so = ocp.solver_options
    so.nlp_solver_max_iter = 100
    so.tol = 1e-6
    so.qp_solver_iter_max = 200
    return ocp


def stage_cost(X: np.ndarray, U: np.ndarray) -> np.ndarray:
    """``Δt · ℓ(x_k, u_k)`` per step: ``X (T, 4)``, ``U (T, 1)`` -> ``(T,)``."""
    return DT * 0.5 * (np.einsum("ti,ij,tj->t", X, Q, X) + np.einsum("ti,ij,tj->t", U, R, U))


def upright(x: np.ndarray) -> bool:
    """Success: the pole within 0.1 rad of upright, slow, the cart near the origin."""
    return bool(abs(x[1]) < 0.1 and abs(x[3]) < 0.5 and abs(x[0]) < 0.5)
