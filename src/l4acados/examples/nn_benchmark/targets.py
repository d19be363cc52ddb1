r"""Speed targets of the NN benchmark (issue 12; paper, Fig. 2, CPU-T1) and their evaluation.

With :math:`t_\mathrm{tool}(N, L)` the time per RTI iteration (the benchmark's statistic)
for horizon ``N`` and ``L`` hidden layers, the speedup of ours over a peer is
:math:`s = t_\mathrm{peer} / t_\mathrm{ours}`, measured side by side in one run. Targets
(:data:`TARGETS`):

- vs L4CasADi: :math:`s \ge 1` at ``N = 1`` (``L = 1`` and ``L = 20``), :math:`s \ge 3.5`
  at ``N = 10, L = 1``, :math:`s \ge 7.4` at ``N = 100, L = 1``, :math:`s \ge 9` at
  ``N = 100, L = 20``;
- vs the paper's own code (``original-paper``, Cython, as the paper timed it):
  :math:`s \ge 1.5` at ``N = 10, L = 1`` and :math:`s \ge 3` at ``N = 100, L = 1``;
- floor: :math:`t_\mathrm{ours}(100, 1) \le 1.3\,(t_\mathrm{model} + t_\mathrm{acados})`,
  the batched model call and acados' own preparation and QP measured separately.

The ctypes replica of the original loop (``original-replica``) gets no target: its
speedups are printed for comparison. :func:`paper_speedup` interpolates the paper's
reported speedups over L4CasADi for other grid points (informative).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass

import numpy as np

__all__ = ["FLOOR_TARGET", "PAPER_SPEEDUPS", "TARGETS", "Target", "evaluate_targets",
           "format_targets", "paper_speedup"]

#: (peer, N, L) -> the speedup of ours over the peer asked for
TARGETS: dict[tuple[str, int, int], float] = {
    ("l4casadi", 1, 1): 1.0, ("l4casadi", 1, 20): 1.0, ("l4casadi", 10, 1): 3.5,
    ("l4casadi", 100, 1): 7.4, ("l4casadi", 100, 20): 9.0,
    ("original-paper", 10, 1): 1.5, ("original-paper", 100, 1): 3.0}
#: ((N, L), bound): ours / (model + acados) at that point
FLOOR_TARGET: tuple[tuple[int, int], float] = ((100, 1), 1.3)

#: (N, L) -> speedup of L4acados over L4CasADi in the paper (CPU-T1)
PAPER_SPEEDUPS: dict[tuple[int, int], float] = {(10, 1): 3.5, (10, 20): 9.0,
                                                (100, 1): 7.4, (100, 20): 30.0}


def paper_speedup(N: int, L: int) -> float:
    """:math:`s^\\star(N, L)` (see module docstring), for ``N >= 10``."""
    if N < 10:
        raise ValueError(f"paper speedups are defined for N >= 10, got N={N}")
    a = (np.log(min(N, 100)) - np.log(10)) / (np.log(100) - np.log(10))
    b = (np.log(min(max(L, 1), 20)) - np.log(1)) / (np.log(20) - np.log(1))
    s = PAPER_SPEEDUPS
    lo = (1 - b) * np.log(s[(10, 1)]) + b * np.log(s[(10, 20)])
    hi = (1 - b) * np.log(s[(100, 1)]) + b * np.log(s[(100, 20)])
    return float(np.exp((1 - a) * lo + a * hi))


@dataclass(frozen=True)
class Target:
    name: str
    required: float  #: the ratio asked for
    achieved: float  #: the ratio measured
    kind: str = "speedup"  #: "speedup" (achieved >= required) or "floor" (achieved <= required)

    @property
    def passed(self) -> bool:
        if self.kind == "floor":
            return self.achieved <= self.required
        return self.achieved >= self.required

    @property
    def shortfall(self) -> float:
        """Relative distance to the target (0 when passed)."""
        if self.passed:
            return 0.0
        if self.kind == "floor":
            return self.achieved / self.required - 1.0
        return 1.0 - self.achieved / self.required

    def line(self) -> str:
        rel = "<=" if self.kind == "floor" else ">="
        text = f"{self.name}: {self.achieved:.2f} (target {rel} {self.required:.2f})"
        if self.passed:
            return f"[PASS] {text}"
        return f"[MISS] {text} -- missed by {100 * self.shortfall:.0f}%"

    def as_dict(self) -> dict:
        return {**asdict(self), "passed": self.passed, "shortfall": self.shortfall}


def evaluate_targets(times: Mapping[tuple[str, int, int], float],
                     floors: Mapping[tuple[int, int], float], *,
                     ours: str = "ours-embedded") -> list[Target]:
    """``times[(tool, N, L)]`` seconds per iteration (one configuration),
    ``floors[(N, L)]`` the measured floor of ``ours``. Targets whose points are not in the
    grid (or whose peer did not run) are left out."""
    out: list[Target] = []
    labels = {"l4casadi": "L4CasADi", "original-paper": "the paper's original code"}
    for (peer, N, L), req in TARGETS.items():
        if (ours, N, L) in times and (peer, N, L) in times:
            s = times[(peer, N, L)] / times[(ours, N, L)]
            out.append(Target(f"{ours} vs {labels[peer]}, N={N}, L={L}", req, s))
    (N, L), bound = FLOOR_TARGET
    if (ours, N, L) in times and (N, L) in floors:
        out.append(Target(f"{ours} time / floor (model + acados), N={N}, L={L}", bound,
                          times[(ours, N, L)] / floors[(N, L)], kind="floor"))
    return out


def format_targets(targets: list[Target]) -> str:
    if not targets:
        return "(no target points in this grid)"
    passed = sum(t.passed for t in targets)
    lines = [t.line() for t in targets]
    lines.append(f"{passed}/{len(targets)} targets met")
    return "\n".join(lines)
