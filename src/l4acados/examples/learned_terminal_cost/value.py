r"""A value-function network trained offline on cost-to-go samples of the long horizon.

**The label** (terminal consistency). The long horizon minimises
:math:`\sum_{k<N_\ell} \Delta t\,\ell(x_k, u_k) + \tfrac12 x_{N_\ell}^\top Q x_{N_\ell}`. Split
at the short horizon :math:`N_s`: by the principle of optimality the tail is the optimal cost
of an :math:`(N_\ell - N_s)`-step problem from :math:`x_{N_s}`,

.. math:: J^*_{N_\ell}(x_0) = \min_{u_0 \dots u_{N_s-1}}\ \sum_{k<N_s} \Delta t\,
   \ell(x_k, u_k) + J^*_{N_\ell - N_s}(x_{N_s}),

so the short horizon with the terminal cost :math:`V = J^*_{N_\ell - N_s}` *is* the long
horizon. :math:`V_\theta` is therefore fitted to :math:`J^*_{N_\ell-N_s}` (not to
:math:`J^*_{N_\ell}`, which would make the short controller look :math:`N_s` steps further
than the long one), sampled where the short controller needs it, at its terminal states:

- the long horizon's closed loops give, per step and for free, the state :math:`x_{N_s}` of
  its plan and the cost of the plan's tail from there (:func:`tail_sample`);
- (full mode) perturbed copies of these states, labelled by an
  :math:`(N_\ell-N_s)`-step solver;
- rounds of data aggregation (DAgger): the short horizon with the current :math:`V_\theta`
  runs in closed loop, the terminal states :math:`x_{N_s}` of its plans are labelled by the
  :math:`(N_\ell-N_s)`-step solver, :math:`V_\theta` is refitted on everything.

**The network**: :math:`r_\theta: \mathbb{R}^4 \to \mathbb{R}^k` (an MLP plus a linear map of the
features), features
:math:`(p, \theta, v, \omega)` scaled and :math:`\sin\theta, \cos\theta` (the angle enters
wrapped *and* unwrapped: the stage cost penalises the unwrapped :math:`\theta`, so
:math:`V` is not periodic in it), two tanh layers (smooth, so the SQP sees a smooth
terminal cost), value :math:`V_\theta(x) = \tfrac12\lVert r_\theta(x)\rVert^2 \ge 0` (a
least-squares terminal cost with Gauss-Newton curvature :math:`\hat L^\top \hat L \succeq 0`).
Trained by full-batch L-BFGS, early-stopped on a held-out 20 %, on
:math:`\big(\sqrt{V_\theta(x)} - \sqrt{J(x)}\big)^2`: errors relative to the size of the
cost, so the small values near upright count as much as the large ones near hanging.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

from l4acados.examples.learned_terminal_cost.problem import Q, stage_cost

_SCALE = (1.0, 1.0, 3.0, 5.0)  # typical |p|, |θ|, |v|, |ω| of the swing-up


class ValueNetwork(torch.nn.Module):
    """``x (n, 4) -> r (n, k)``, :math:`V(x) = \\tfrac12\\lVert r(x)\\rVert^2`."""

    def __init__(self, k: int = 8, width: int = 64):
        super().__init__()
        self.register_buffer("scale", torch.tensor(_SCALE, dtype=torch.float64))
        self.net = torch.nn.Sequential(
            torch.nn.Linear(6, width), torch.nn.Tanh(), torch.nn.Linear(width, width),
            torch.nn.Tanh(), torch.nn.Linear(width, k)).double()
        #: a linear path beside the MLP: far from the data V grows quadratically (as an
        #: LQR value does) instead of flattening out into spurious minima
        self.linear = torch.nn.Linear(6, k, bias=False).double()
        self.k = k

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        s = x / self.scale
        feats = torch.cat([s, torch.sin(x[:, 1:2]), torch.cos(x[:, 1:2])], dim=1)
        return self.net(feats) + self.linear(feats)

    def value(self, x: torch.Tensor) -> torch.Tensor:
        return 0.5 * (self.forward(x) ** 2).sum(dim=1)


def tail_sample(X: np.ndarray, U: np.ndarray, start: int) -> tuple[np.ndarray, float]:
    """The state ``X[start]`` of a plan ``X (N+1, 4)``, ``U (N, 1)`` and the cost of the
    plan's tail from it: :math:`\\sum_{k \\ge s} \\Delta t\\,\\ell(x_k, u_k) + \\tfrac12
    x_N^\\top Q x_N` (acados' cost of the plan restricted to the stages ``start..N``)."""
    xN = X[-1]
    return X[start].copy(), float(stage_cost(X[start:-1], U[start:]).sum() + 0.5 * xN @ Q @ xN)


def train_value(X: np.ndarray, J: np.ndarray, *, k: int = 8, width: int = 64,
                iterations: int = 500, seed: int = 0, progress: Callable | None = None,
                init: ValueNetwork | None = None) -> tuple[ValueNetwork, dict]:
    """Fit :class:`ValueNetwork` to the samples ``X (n, 4)``, ``J (n,)``; returns it (eval
    mode) and fit statistics (relative RMS error of :math:`V` on the training samples and
    on a held-out 20 %, which also picks the iterate: early stopping, so the held-out
    figure is optimistic). ``init``: start from these weights (a refit after
    aggregation)."""
    torch.manual_seed(seed)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # a tiny network: threads only cost here
    rng = np.random.default_rng(seed)
    idx = rng.permutation(len(J))
    n_val = max(1, len(J) // 5)
    val, tr = idx[:n_val], idx[n_val:]
    Xt, Jt = torch.tensor(X), torch.tensor(J)
    net = ValueNetwork(k, width)
    if init is not None:
        net.load_state_dict(init.state_dict())
    # full-batch L-BFGS (strong Wolfe line search): on a few thousand samples it fits in
    # seconds what Adam fits in minutes, and more closely
    opt = torch.optim.LBFGS(net.parameters(), lr=1.0, max_iter=iterations,
                            max_eval=2 * iterations, history_size=50,
                            tolerance_grad=1e-12, tolerance_change=1e-14,
                            line_search_fn="strong_wolfe")
    Xtr, sq = Xt[tr], torch.sqrt(Jt[tr])
    Xva, sq_va = Xt[val], torch.sqrt(Jt[val])
    bar = progress(total=2 * iterations, desc="training V (loss evaluations)",
                   leave=False) if progress else None
    # early stopping: keep the weights with the lowest held-out loss seen (the labels come
    # from local solvers and are noisy; run to convergence, L-BFGS fits the noise)
    best: list = [np.inf, None]

    def closure():
        opt.zero_grad()
        loss = ((torch.sqrt(net.value(Xtr) + 1e-9) - sq) ** 2).mean()
        loss.backward()
        with torch.no_grad():
            lv = float(((torch.sqrt(net.value(Xva) + 1e-9) - sq_va) ** 2).mean())
        if lv < best[0]:
            best[0], best[1] = lv, {n: t.detach().clone() for n, t in net.state_dict().items()}
        if bar is not None:
            bar.update(1)
        return loss

    opt.step(closure)
    if bar is not None:
        bar.close()
    net.load_state_dict(best[1])
    net.eval()
    torch.set_num_threads(threads)
    with torch.no_grad():
        v = net.value(Xt).numpy()

    def rel(i):
        return float(np.sqrt(np.mean((v[i] - J[i]) ** 2)) / np.sqrt(np.mean(J[i] ** 2)))

    return net, {"samples": int(len(J)), "rel_rms_train": rel(tr), "rel_rms_heldout": rel(val)}
