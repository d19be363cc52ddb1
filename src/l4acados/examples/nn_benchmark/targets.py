r"""Speed targets of the NN benchmark (paper, Fig. 2, CPU-T1) and their evaluation.

With :math:`t_\mathrm{tool}(N, L)` the mean time per RTI iteration for horizon ``N`` and
``L`` hidden layers, the speedup of ours over a tool is
:math:`s = t_\mathrm{tool} / t_\mathrm{ours}`. Targets:

- vs L4CasADi, every ``N >= 10``: :math:`s \ge s^\star(N, L)`, with the paper's values
  :math:`s^\star(10, 1) = 3.5`, :math:`s^\star(10, 20) = 9`, :math:`s^\star(100, 1) = 7.4`,
  :math:`s^\star(100, 20) = 30`, interpolated linearly in :math:`(\log N, \log L)` between
  them, constant for ``N > 100`` and clamped to ``1 <= L <= 20``;
- vs L4CasADi at ``N = 1``: :math:`s \ge 1` (not slower);
- vs the original per-stage loop: :math:`s \ge 3` at ``L = 1, N = 100`` and :math:`s \ge 1`
  everywhere;
- floor: :math:`t_\mathrm{ours}(100, 1) \le 1.5\,(t_\mathrm{model} + t_\mathrm{acados})`, the
  batched model call and acados' own preparation and QP measured separately.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass

import numpy as np

__all__ = ["PAPER_SPEEDUPS", "Target", "evaluate_targets", "paper_speedup", "format_targets"]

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
    """``times[(tool, N, L)]`` mean seconds per iteration (one configuration),
    ``floors[(N, L)]`` the measured floor of ``ours``. Targets whose points are not in the
    grid are left out."""
    out: list[Target] = []
    points = sorted({(N, L) for (tool, N, L) in times if tool == ours})
    for N, L in points:
        t = times[(ours, N, L)]
        if ("l4casadi", N, L) in times:
            s = times[("l4casadi", N, L)] / t
            req = 1.0 if N == 1 else (paper_speedup(N, L) if N >= 10 else None)
            if req is not None:
                label = "not slower" if N == 1 else "paper's speedup"
                out.append(Target(f"{ours} vs L4CasADi, N={N}, L={L} ({label})", req, s))
        if ("original", N, L) in times:
            s = times[("original", N, L)] / t
            req = 3.0 if (N, L) == (100, 1) else 1.0
            out.append(Target(f"{ours} vs original loop, N={N}, L={L}", req, s))
        if (N, L) == (100, 1) and (N, L) in floors:
            out.append(Target(f"{ours} time / floor (model + acados), N=100, L=1", 1.5,
                              t / floors[(N, L)], kind="floor"))
    return out


def format_targets(targets: list[Target]) -> str:
    if not targets:
        return "(no target points in this grid)"
    passed = sum(t.passed for t in targets)
    lines = [t.line() for t in targets]
    lines.append(f"{passed}/{len(targets)} targets met")
    return "\n".join(lines)
