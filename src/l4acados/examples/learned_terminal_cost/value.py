r"""A value-function network trained offline on cost-to-go samples of the long horizon.

Samples: states :math:`x` visited by the long-horizon MPC in closed loop from random
initial states near hanging (and, in full mode, perturbed copies of them), each labelled by
the long horizon's optimal cost :math:`J^*_{N_\text{long}}(x)` (acados' ``get_cost()``: the
:math:`\Delta t`-scaled stage costs plus the terminal cost).

Network: :math:`r_\theta: \mathbb{R}^4 \to \mathbb{R}^k` (inputs scaled, :math:`\sin\theta,
\cos\theta` and :math:`\theta` as features, two tanh layers), value
:math:`V_\theta(x) = \tfrac12\lVert r_\theta(x)\rVert^2 \ge 0`, trained by Adam on
:math:`\big(\sqrt{V_\theta(x)} - \sqrt{J^*(x)}\big)^2` (errors relative to the size of the
cost, so the small values near upright count as much as the large ones near hanging).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

from l4acados.examples.learned_terminal_cost.problem import DT, PAR, X_HANGING
from l4acados.examples.pendulum.model import cartpole_rk4

_SCALE = (1.0, 1.0, 3.0, 5.0)  # typical |p|, |θ|, |v|, |ω| of the swing-up


class ValueNetwork(torch.nn.Module):
    """``x (n, 4) -> r (n, k)``, :math:`V(x) = \\tfrac12\\lVert r(x)\\rVert^2`."""

    def __init__(self, k: int = 8, width: int = 32):
        super().__init__()
        self.register_buffer("scale", torch.tensor(_SCALE, dtype=torch.float64))
        self.net = torch.nn.Sequential(
            torch.nn.Linear(6, width), torch.nn.Tanh(), torch.nn.Linear(width, width),
            torch.nn.Tanh(), torch.nn.Linear(width, k)).double()
        self.k = k

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        s = x / self.scale
        feats = torch.cat([s, torch.sin(x[:, 1:2]), torch.cos(x[:, 1:2])], dim=1)
        return self.net(feats)

    def value(self, x: torch.Tensor) -> torch.Tensor:
        return 0.5 * (self.forward(x) ** 2).sum(dim=1)


def sample_cost_to_go(solve: Callable[[np.ndarray], tuple[np.ndarray, float, bool]],
                      *, trajectories: int, steps: int, perturbations: int, seed: int,
                      progress: Callable | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(X (n, 4), J (n,))``: states of long-horizon closed loops and their optimal cost.

    ``solve(x) -> (u, J*(x), ok)`` is one long-horizon MPC step (warm-started by the
    caller's solver). Only converged solves are kept.
    """
    rng = np.random.default_rng(seed)
    X, J = [], []
    bar = progress(total=trajectories * steps, desc="cost-to-go samples") if progress else None
    for _ in range(trajectories):
        x = X_HANGING + rng.uniform([-0.5, -0.6, -0.5, -1.0], [0.5, 0.6, 0.5, 1.0])
        for _ in range(steps):
            u, cost, ok = solve(x)
            if ok:
                X.append(x.copy())
                J.append(cost)
            for _ in range(perturbations):
                xp = x + rng.normal(0.0, [0.1, 0.1, 0.3, 0.5])
                _, cp, okp = solve(xp)
                if okp:
                    X.append(xp)
                    J.append(cp)
            if perturbations:
                solve(x)  # back on the trajectory's warm start
            x = cartpole_rk4(x, u, DT, PAR)
            if bar is not None:
                bar.update(1)
    if bar is not None:
        bar.close()
    return np.array(X), np.array(J)


def train_value(X: np.ndarray, J: np.ndarray, *, k: int = 8, epochs: int = 1500,
                seed: int = 0, progress: Callable | None = None) -> tuple[ValueNetwork, dict]:
    """Fit :class:`ValueNetwork` to the samples; returns it (eval mode) and fit statistics
    (relative RMS error of :math:`V` on the training and on a held-out 20 %)."""
    torch.manual_seed(seed)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # a tiny network: threads only cost here
    rng = np.random.default_rng(seed)
    idx = rng.permutation(len(J))
    n_val = max(1, len(J) // 5)
    val, tr = idx[:n_val], idx[n_val:]
    Xt, Jt = torch.tensor(X), torch.tensor(J)
    net = ValueNetwork(k)
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, epochs)
    it = range(epochs)
    if progress:
        it = progress(it, desc="training V")
    for _ in it:
        opt.zero_grad()
        v = net.value(Xt[tr])
        loss = ((torch.sqrt(v + 1e-9) - torch.sqrt(Jt[tr])) ** 2).mean()
        loss.backward()
        opt.step()
        sched.step()
    net.eval()
    torch.set_num_threads(threads)
    with torch.no_grad():
        v = net.value(Xt).numpy()

    def rel(i):
        return float(np.sqrt(np.mean((v[i] - J[i]) ** 2)) / np.sqrt(np.mean(J[i] ** 2)))

    return net, {"samples": int(len(J)), "rel_rms_train": rel(tr), "rel_rms_heldout": rel(val)}
