r"""A closed race track as a smooth, arc-length-parameterised centerline.

The centerline is built from straight and circular-arc segments (a "Scalextric" layout
with corners of different radii), closed exactly by solving for the lengths of two
straights, smoothed by a periodic Gaussian filter (so the curvature changes continuously,
like a clothoid transition) and finally re-sampled at equal arc length and written as a
truncated real Fourier series in the arc length :math:`\theta \in [0, L)`:

.. math::
   x_c(\theta) = a_0 + \sum_{k=1}^{K} a_k \cos(\omega_k\theta) + b_k \sin(\omega_k\theta),
   \qquad \omega_k = 2\pi k / L,

likewise :math:`y_c(\theta)`. The series is periodic (laps need no wrapping), analytic
(CasADi differentiates it exactly for acados) and cheap: :math:`\cos(\omega_k\theta),
\sin(\omega_k\theta)` come from one ``sin``/``cos`` and the angle-addition recursion.
The tangent angle :math:`\Phi(\theta)` is that of :math:`c'(\theta)`
(:math:`\lVert c'\rVert \approx 1` up to the fit error).

Contouring and lag errors of a position :math:`(X, Y)` at progress :math:`\theta`
(Liniger et al. 2015, MPCC):

.. math::
   e^c =  \sin\Phi\,(X - x_c) - \cos\Phi\,(Y - y_c),\qquad
   e^l = -\cos\Phi\,(X - x_c) - \sin\Phi\,(Y - y_c).

At the projection of the car onto the centerline :math:`e^l = 0` and :math:`e^c` is the
signed distance to the centerline, positive to the *right* of the driving direction.
The track is :math:`|e^c| \le w/2` wide (``width`` :math:`w`).

Shapes: ``theta`` is a scalar or ``(n,)``; :meth:`Track.centerline` returns ``(n, 2)``
points and :meth:`Track.tangent_angle` ``(n,)``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import casadi as ca
import numpy as np

from l4acados.errors import ShapeError

__all__ = ["Segment", "Track", "default_track", "segment_polyline"]


@dataclass(frozen=True)
class Segment:
    """A straight (``radius=None``) of ``length`` [m], or an arc of ``radius`` [m] turning by
    ``angle`` [rad] (positive: left). ``free=True`` marks a straight whose length is solved
    for so that the layout closes."""

    kind: Literal["straight", "arc"]
    length: float = 0.0
    radius: float | None = None
    angle: float = 0.0
    free: bool = False

    @staticmethod
    def straight(length: float = 0.0, *, free: bool = False) -> Segment:
        return Segment("straight", float(length), free=free)

    @staticmethod
    def arc(radius: float, angle_deg: float) -> Segment:
        return Segment("arc", abs(float(radius) * np.deg2rad(angle_deg)), float(radius),
                       float(np.deg2rad(angle_deg)))


def _close_layout(segments: Sequence[Segment]) -> list[Segment]:
    """Solve the lengths of the two ``free`` straights that make the layout close."""
    heading = 0.0
    fixed = np.zeros(2)
    dirs = []
    for seg in segments:
        if seg.kind == "straight":
            d = np.array([np.cos(heading), np.sin(heading)])
            if seg.free:
                dirs.append(d)
            else:
                fixed += seg.length * d
        else:
            r, a = seg.radius, seg.angle
            # chord of the arc: centre to the left for a > 0
            fixed += r * np.array([np.sin(heading + a) - np.sin(heading),
                                   -np.cos(heading + a) + np.cos(heading)]) * np.sign(a)
            heading += a
    if not np.isclose(heading, 2 * np.pi, atol=1e-9):
        raise ValueError(f"track layout: expected a total turning of 360 deg, got "
                         f"{np.rad2deg(heading):.3f} deg")
    if len(dirs) != 2:
        raise ValueError(f"track layout: expected exactly two free straights, got {len(dirs)}")
    lengths = np.linalg.solve(np.column_stack(dirs), -fixed)
    if np.any(lengths <= 0):
        raise ValueError(f"track layout: the free straights would get lengths {lengths}; "
                         f"expected positive lengths (change the fixed segments)")
    out, i = [], 0
    for seg in segments:
        if seg.free:
            out.append(Segment.straight(float(lengths[i])))
            i += 1
        else:
            out.append(seg)
    return out


def segment_polyline(segments: Sequence[Segment], ds: float = 2e-3) -> np.ndarray:
    """Points ``(n, 2)`` of the closed layout, spaced ``≈ ds`` in arc length (no repeat
    of the first point at the end)."""
    pts = []
    pos, heading = np.zeros(2), 0.0
    for seg in segments:
        n = max(int(np.ceil(seg.length / ds)), 1)
        s = np.arange(n) / n * seg.length
        if seg.kind == "straight":
            d = np.array([np.cos(heading), np.sin(heading)])
            pts.append(pos + s[:, None] * d)
            pos = pos + seg.length * d
        else:
            r, a = seg.radius, seg.angle
            sgn = np.sign(a)
            centre = pos + sgn * r * np.array([-np.sin(heading), np.cos(heading)])
            ang = heading + sgn * s / r
            pts.append(centre + sgn * r * np.column_stack([np.sin(ang), -np.cos(ang)]))
            heading += a
            pos = centre + sgn * r * np.array([np.sin(heading), -np.cos(heading)])
    return np.vstack(pts)


def _resample_arc_length(points: np.ndarray, n: int) -> tuple[np.ndarray, float]:
    closed = np.vstack([points, points[:1]])
    seg = np.linalg.norm(np.diff(closed, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    L = float(s[-1])
    su = np.arange(n) / n * L
    return np.column_stack([np.interp(su, s, closed[:, 0]), np.interp(su, s, closed[:, 1])]), L


class Track:
    """Closed centerline as a Fourier series in arc length (see module docstring).

    Parameters
    ----------
    segments:
        The layout (total turning +360 deg, two ``free`` straights).
    width:
        Track width ``w`` [m]; the hard limit is ``|e_c| <= w / 2``.
    smoothing:
        Standard deviation [m] of the Gaussian that smooths the layout (curvature
        transitions over about ``±2 smoothing``).
    harmonics:
        Number ``K`` of Fourier harmonics kept.
    """

    def __init__(self, segments: Sequence[Segment], *, width: float = 0.4,
                 smoothing: float = 0.1, harmonics: int = 60, name: str = "track"):
        if not width > 0:
            raise ValueError(f"width: expected > 0, got {width}")
        self.name = name
        self.segments = _close_layout(segments)
        self.width = float(width)
        raw = segment_polyline(self.segments)
        # 1) periodic Gaussian smoothing of the layout (by its FFT over the raw arc length)
        pts, L_raw = _resample_arc_length(raw, 4096)
        z = pts[:, 0] + 1j * pts[:, 1]
        freq = np.fft.fftfreq(z.size, d=L_raw / z.size) * 2 * np.pi
        zs = np.fft.ifft(np.fft.fft(z) * np.exp(-0.5 * (freq * smoothing) ** 2))
        smooth = np.column_stack([zs.real, zs.imag])
        # 2) equal-arc-length samples of the smoothed curve -> real Fourier series
        pts, L = _resample_arc_length(smooth, 4096)
        pts, L = _resample_arc_length(pts, 4096)  # second pass: polyline length converged
        # start the lap (θ = 0) in the middle of the first segment
        start = np.array([0.5 * self.segments[0].length, 0.0]) if (
            self.segments[0].kind == "straight") else raw[0]
        pts = np.roll(pts, -int(np.argmin(np.sum((pts - start) ** 2, axis=1))), axis=0)
        self.length = L
        K = int(harmonics)
        cx = np.fft.rfft(pts[:, 0]) / pts.shape[0]
        cy = np.fft.rfft(pts[:, 1]) / pts.shape[0]
        self.harmonics = K
        self._omega = 2 * np.pi * np.arange(1, K + 1) / L
        self._a0 = np.array([cx[0].real, cy[0].real])
        # x = a0 + sum a_k cos + b_k sin with a_k = 2 Re c_k, b_k = -2 Im c_k
        self._a = np.stack([2 * cx[1:K + 1].real, 2 * cy[1:K + 1].real])  # (2, K)
        self._b = np.stack([-2 * cx[1:K + 1].imag, -2 * cy[1:K + 1].imag])  # (2, K)

    # ---------------------------------------------------------------- numpy side
    def _series(self, theta, order: int = 0) -> np.ndarray:
        """``d^order c/dθ^order`` via ``Re Σ_k (a_k - i b_k) (iω_k)^order e^{iω_kθ}``."""
        th = np.atleast_1d(np.asarray(theta, dtype=float))
        if th.ndim != 1:
            raise ShapeError(f"theta: expected a scalar or shape (n,), got {np.shape(theta)}")
        E = np.exp(1j * np.outer(th, self._omega)) * (1j * self._omega) ** order
        out = (E @ (self._a - 1j * self._b).T).real
        if order == 0:
            out = out + self._a0
        return out

    def centerline(self, theta) -> np.ndarray:
        """Centerline points ``(n, 2)`` at arc lengths ``theta`` ``(n,)``."""
        return self._series(theta, 0)

    def derivative(self, theta, order: int = 1) -> np.ndarray:
        """``d^order c / dθ^order``, shape ``(n, 2)``."""
        return self._series(theta, order)

    def tangent_angle(self, theta) -> np.ndarray:
        d = self.derivative(theta, 1)
        return np.arctan2(d[:, 1], d[:, 0])

    def curvature(self, theta) -> np.ndarray:
        """Signed curvature ``κ(θ)`` [1/m] (positive: left turn), shape ``(n,)``."""
        d1, d2 = self.derivative(theta, 1), self.derivative(theta, 2)
        return (d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) / np.linalg.norm(d1, axis=1) ** 3

    def errors(self, position, theta) -> tuple[np.ndarray, np.ndarray]:
        """Contouring and lag errors ``(e_c (n,), e_l (n,))`` of positions ``(n, 2)``."""
        p = np.atleast_2d(np.asarray(position, dtype=float))
        c = self.centerline(theta)
        phi = self.tangent_angle(theta)
        dx, dy = p[:, 0] - c[:, 0], p[:, 1] - c[:, 1]
        return np.sin(phi) * dx - np.cos(phi) * dy, -np.cos(phi) * dx - np.sin(phi) * dy

    def project(self, position, theta_guess: float | None = None, *,
                window: float = 0.5) -> float:
        """Arc length of the centerline point closest to ``position`` (2,).

        With ``theta_guess`` the search stays within ``±window`` [m] of it (the car moves
        little per step, and the progress keeps counting laps); without, the whole lap is
        searched. Returns an unwrapped ``θ`` near ``theta_guess``.
        """
        p = np.asarray(position, dtype=float).reshape(2)
        if theta_guess is None:
            grid = np.linspace(0.0, self.length, 2000, endpoint=False)
        else:
            grid = theta_guess + np.linspace(-window, window, 101)
        d2 = np.sum((self.centerline(grid) - p) ** 2, axis=1)
        th = float(grid[int(np.argmin(d2))])
        h = grid[1] - grid[0]
        for _ in range(8):  # Newton on (c(θ) - p)·c'(θ) = 0, kept inside the bracket
            c, d1, d2_ = (self.centerline(th)[0], self.derivative(th, 1)[0],
                          self.derivative(th, 2)[0])
            g = (c - p) @ d1
            H = d1 @ d1 + (c - p) @ d2_
            step = -g / H if H > 1e-9 else -g
            step = float(np.clip(step, -h, h))
            th += step
            if abs(step) < 1e-10:
                break
        return th

    # --------------------------------------------------------------- CasADi side
    def casadi_centerline(self, theta) -> tuple:
        """``(x_c, y_c, cos Φ, sin Φ)`` as CasADi expressions of ``theta`` (SX or MX)."""
        c1, s1 = ca.cos(self._omega[0] * theta), ca.sin(self._omega[0] * theta)
        ck, sk = c1, s1
        x, y = self._a0[0], self._a0[1]
        dx, dy = 0.0, 0.0
        for k in range(self.harmonics):
            if k > 0:
                ck, sk = ck * c1 - sk * s1, sk * c1 + ck * s1
            w = self._omega[k]
            ax, ay, bx, by = self._a[0, k], self._a[1, k], self._b[0, k], self._b[1, k]
            x = x + ax * ck + bx * sk
            y = y + ay * ck + by * sk
            dx = dx + w * (bx * ck - ax * sk)
            dy = dy + w * (by * ck - ay * sk)
        norm = ca.sqrt(dx * dx + dy * dy)
        return x, y, dx / norm, dy / norm

    def casadi_errors(self, X, Y, theta) -> tuple:
        """``(e_c, e_l)`` as CasADi expressions (module docstring)."""
        xc, yc, cphi, sphi = self.casadi_centerline(theta)
        return (sphi * (X - xc) - cphi * (Y - yc), -cphi * (X - xc) - sphi * (Y - yc))

    def boundaries(self, n: int = 800) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(centerline, left, right)`` polylines ``(n, 2)`` for plots."""
        th = np.linspace(0.0, self.length, n)
        c = self.centerline(th)
        phi = self.tangent_angle(th)
        nrm = np.column_stack([-np.sin(phi), np.cos(phi)])
        return c, c + 0.5 * self.width * nrm, c - 0.5 * self.width * nrm


def default_track(*, width: float = 0.4, harmonics: int = 60) -> Track:
    """The circuit of this example: lap ≈ 10 m, a 3 m main straight, corners of radius
    0.25 to 0.5 m and a right-right S through the infield."""
    S, A = Segment.straight, Segment.arc
    layout = [
        S(free=True),  # main straight, heading east
        A(0.4, 90),  # left, heading north
        S(0.6),
        A(0.3, 90),  # left, heading west
        S(0.5),
        A(0.25, 90),  # tight left, heading south
        A(0.3, -90),  # right, heading west
        A(0.3, -90),  # right, heading north
        S(0.3),
        A(0.35, 90),  # left, heading west
        S(1.2),  # back straight
        A(0.5, 90),  # left, heading south
        S(free=True),
        A(0.5, 90),  # left onto the main straight
    ]
    return Track(layout, width=width, harmonics=harmonics, name="l4a_circuit")
