"""The analytic cart-pole residual the equivalence tests share (plain acados gets it as
DISCRETE dynamics ``RK4(f) + B g``, l4acados as a residual model).

``g(z) = (A w sin θ, B v + C F cos θ)`` on ``z = (p, θ, v, ω, F)``, ``B_RES`` puts it on the
velocities.
"""

from __future__ import annotations

import numpy as np

A_, B_, C_ = 0.05, -0.1, 0.02
B_RES = np.array([[0, 0], [0, 0], [1.0, 0], [0, 1.0]])


def g_numpy(z: np.ndarray) -> np.ndarray:
    """``(N, 5) -> (N, 2)``."""
    th, v, w, F = z[:, 1], z[:, 2], z[:, 3], z[:, 4]
    return np.stack([A_ * w * np.sin(th), B_ * v + C_ * F * np.cos(th)], axis=1)


def g_jac(z: np.ndarray) -> np.ndarray:
    """``(N, 5) -> (N, 2, 5)``."""
    th, w, F = z[:, 1], z[:, 3], z[:, 4]
    J = np.zeros((z.shape[0], 2, 5))
    J[:, 0, 1] = A_ * w * np.cos(th)
    J[:, 0, 3] = A_ * np.sin(th)
    J[:, 1, 2] = B_
    J[:, 1, 1] = -C_ * F * np.sin(th)
    J[:, 1, 4] = C_ * np.cos(th)
    return J
