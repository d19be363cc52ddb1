r"""The ISO 3888-1 double lane change as a reference path with boundaries.

ISO 3888-1 (passenger cars, severe lane change, part 1: double lane change) lays out five
sections of fixed length, whose widths follow from the vehicle width :math:`w` [m]:

=========  ==========  ==========================  ==================================
section    length [m]  lane width [m]              lateral position
=========  ==========  ==========================  ==================================
1 entry    15          :math:`1.1 w + 0.25`        right edge on the base line, y = 0
2 change   30          (free)
3 offset   25          :math:`w + 1`               right edge at y = 3.5 (the offset)
4 change   25          (free)
5 exit     15          :math:`1.3 w + 0.25` (≤ 3)  right edge on the base line, y = 0
=========  ==========  ==========================  ==================================

(the 2018 edition's widths; the 1999 edition had :math:`1.2 w + 0.25` for section 3).
The lateral offset of 3.5 m is measured, as we read the standard's figure, between the
right-hand edges of sections 1 and 3; sections 1 and 5 share the right-hand edge line.

As in the paper, the corridor does not widen in the free sections 2 and 4: both the lane
edges and the reference path (through the lane centres) are blended between neighbouring
lanes with the quintic smoothstep :math:`s(t) = 10t^3 - 15t^4 + 6t^5` (zero slope and
curvature at both ends, so the path curvature is continuous). The lanes are extended by a
run-in before section 1 and a run-out after section 5 (for the prediction horizon).

The path is parameterised by the course coordinate :math:`θ` (metres along the base line,
section 1 starts at 0): reference point :math:`(θ, y_c(θ))`, tangent angle
:math:`φ = \arctan y_c'(θ)`. With the position :math:`(p_x, p_y)` of the centre of gravity

.. math::
   e^c = -\sin φ\,(p_x - θ) + \cos φ\,(p_y - y_c),\qquad
   e^l = \cos φ\,(p_x - θ) + \sin φ\,(p_y - y_c)

(contouring error, positive to the left, and lag error). The track-boundary constraint
keeps the whole vehicle body inside the corridor (normal distances, the edges treated as
locally parallel to the path; the body's yaw relative to the path is neglected):

.. math::
   -b_r(θ) \le e^c \le b_l(θ),\qquad
   b_l = (y_l - y_c)\cos φ - \tfrac{w}{2},\quad b_r = (y_c - y_r)\cos φ - \tfrac{w}{2}.

:math:`θ` advances up to 4 % faster than the arc length (path slope ≤ 0.27, in section 4).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import casadi as ca
import numpy as np

from l4acados.errors import ShapeError

__all__ = ["IsoDoubleLaneChange", "smoothstep"]


def smoothstep(t):
    """Quintic smoothstep of ``t`` clipped to [0, 1] (CasADi or numpy)."""
    if isinstance(t, (ca.SX, ca.MX, ca.DM)):
        t = ca.fmin(ca.fmax(t, 0.0), 1.0)
    else:
        t = np.clip(t, 0.0, 1.0)
    return t * t * t * (10.0 - 15.0 * t + 6.0 * t * t)


@dataclass(frozen=True)
class IsoDoubleLaneChange:
    """ISO 3888-1 double-lane-change course for a vehicle of width ``vehicle_width`` [m]."""

    vehicle_width: float = 1.85
    lengths: tuple[float, float, float, float, float] = (15.0, 30.0, 25.0, 25.0, 15.0)
    lateral_offset: float = 3.5  #: right edge of section 3 above the base line [m]
    run_in: float = 20.0  #: straight lane-1 extension before section 1 [m]
    run_out: float = 60.0  #: straight lane-5 extension after section 5 [m]

    def __post_init__(self):
        if not self.vehicle_width > 0:
            raise ValueError(f"vehicle_width: expected > 0, got {self.vehicle_width}")
        if len(self.lengths) != 5 or min(self.lengths) <= 0:
            raise ShapeError(f"lengths: expected 5 positive section lengths, got {self.lengths}")

    # ------------------------------------------------------------------ layout
    @property
    def lane_widths(self) -> tuple[float, float, float]:
        """Widths of sections 1, 3, 5 [m] (ISO 3888-1:2018)."""
        w = self.vehicle_width
        return 1.1 * w + 0.25, w + 1.0, min(1.3 * w + 0.25, 3.0)

    @property
    def section_starts(self) -> np.ndarray:
        """Start coordinates of sections 1..5 and the end of section 5, (6,) [m]."""
        return np.concatenate([[0.0], np.cumsum(self.lengths)])

    @property
    def length(self) -> float:
        return float(self.section_starts[-1])

    @property
    def theta_range(self) -> tuple[float, float]:
        return -self.run_in, self.length + self.run_out

    def _lanes(self) -> tuple[np.ndarray, np.ndarray]:
        """Right and left edges of the lanes of sections 1, 3, 5, each (3,)."""
        w1, w3, w5 = self.lane_widths
        right = np.array([0.0, self.lateral_offset, 0.0])
        return right, right + np.array([w1, w3, w5])

    def _blend(self, theta, values):
        """Lane value in sections 1/3/5, smoothstep-blended over sections 2 and 4."""
        s = self.section_starts
        out = values[0]
        for (a, b), v0, v1 in zip([(s[1], s[2]), (s[3], s[4])], values[:-1], values[1:],
                                  strict=True):
            out = out + (v1 - v0) * smoothstep((theta - a) / (b - a))
        return out

    def edges(self, theta):
        """``(y_right, y_centre, y_left)`` at ``θ`` (CasADi or numpy)."""
        right, left = self._lanes()
        yr = self._blend(theta, right)
        yl = self._blend(theta, left)
        return yr, 0.5 * (yr + yl), yl

    # ----------------------------------------------------------- CasADi maps
    @cached_property
    def _path_function(self) -> ca.Function:
        th = ca.SX.sym("theta")
        yr, yc, yl = self.edges(th)
        slope = ca.jacobian(yc, th)
        phi = ca.atan(slope)
        half = 0.5 * self.vehicle_width
        bl = (yl - yc) * ca.cos(phi) - half
        br = (yc - yr) * ca.cos(phi) - half
        return ca.Function("iso3888_path", [th], [yc, phi, bl, br],
                           ["theta"], ["y_c", "phi", "b_left", "b_right"])

    def errors(self, px, py, theta):
        """``(e_c, e_l)`` as CasADi expressions (see module docstring)."""
        yc, phi, _, _ = self._path_function(theta)
        dx, dy = px - theta, py - yc
        e_c = -ca.sin(phi) * dx + ca.cos(phi) * dy
        e_l = ca.cos(phi) * dx + ca.sin(phi) * dy
        return e_c, e_l

    def boundary_constraints(self, px, py, theta):
        """``h = (e_c - b_l, -e_c - b_r)``, both ``<= 0`` inside the corridor (CasADi)."""
        e_c, _ = self.errors(px, py, theta)
        _, _, bl, br = self._path_function(theta)
        return ca.vertcat(e_c - bl, -e_c - br)

    # ------------------------------------------------------------ numpy side
    def project(self, px: float, py: float, theta_guess: float | None = None) -> float:
        """Course coordinate ``θ`` of the closest path point (a few Newton steps on e_l)."""
        th = float(px if theta_guess is None else theta_guess)
        for _ in range(5):
            yc, phi, _, _ = (float(a) for a in self._path_function(th))
            e_l = np.cos(phi) * (px - th) + np.sin(phi) * (py - yc)
            th += e_l  # ∂e_l/∂θ ≈ -1/cos φ ≈ -1 near the path
            if abs(e_l) < 1e-9:
                break
        return th

    def evaluate(self, theta: np.ndarray) -> dict[str, np.ndarray]:
        """Path data at ``θ`` (n,): ``y_c, phi, b_left, b_right, y_left, y_right``."""
        th = np.atleast_1d(np.asarray(theta, dtype=float))
        out = self._path_function.map(th.size)(th[None, :])
        yr, yc, yl = self.edges(th)
        return {"y_c": np.asarray(out[0]).ravel(), "phi": np.asarray(out[1]).ravel(),
                "b_left": np.asarray(out[2]).ravel(), "b_right": np.asarray(out[3]).ravel(),
                "y_left": np.asarray(yl, dtype=float), "y_right": np.asarray(yr, dtype=float)}

    def lateral_errors(self, px: np.ndarray, py: np.ndarray) -> dict[str, np.ndarray]:
        """Contouring error and boundary margins of positions ``(n,)`` (projected onto the path).

        Returns ``theta, e_c`` and ``margin`` = min(b_l - e_c, b_r + e_c) (negative: the
        vehicle body is outside the corridor).
        """
        px, py = np.asarray(px, dtype=float).ravel(), np.asarray(py, dtype=float).ravel()
        theta = np.array([self.project(a, b) for a, b in zip(px, py, strict=True)])
        d = self.evaluate(theta)
        e_c = -np.sin(d["phi"]) * (px - theta) + np.cos(d["phi"]) * (py - d["y_c"])
        margin = np.minimum(d["b_left"] - e_c, d["b_right"] + e_c)
        return {"theta": theta, "e_c": e_c, "margin": margin}
