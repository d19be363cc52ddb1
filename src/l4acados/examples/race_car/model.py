r"""Dynamic bicycle model of a 1:43-scale RC race car with simplified Pacejka tires.

State :math:`x = (X, Y, \psi, v_x, v_y, \omega, T, \delta, \theta) \in \mathbb{R}^9`:
position and heading in the world frame, longitudinal/lateral velocity and yaw rate in the
body frame, drive command ("torque", duty cycle) :math:`T`, steering angle :math:`\delta`
and track progress :math:`\theta`. Input :math:`u = (\dot T, \dot\delta, \dot\theta)`:
the actuators and the progress are integrators (Liniger et al. 2015, MPCC).

.. math::
   \dot X &= v_x\cos\psi - v_y\sin\psi, \quad \dot Y = v_x\sin\psi + v_y\cos\psi,
   \quad \dot\psi = \omega,\\
   m\dot v_x &= F_{r,x} + F_{f,x}\cos\delta - F_{f,y}\sin\delta + m v_y\omega,\\
   m\dot v_y &= F_{r,y} + F_{f,x}\sin\delta + F_{f,y}\cos\delta - m v_x\omega,\\
   I_z\dot\omega &= l_f\,(F_{f,y}\cos\delta + F_{f,x}\sin\delta) - l_r F_{r,y},\\
   \dot T &= u_1,\quad \dot\delta = u_2,\quad \dot\theta = u_3,

with the drivetrain force :math:`F_x = (C_{m1} - C_{m2} v_x)\,T - C_{r0}\tanh(v_x/v_\epsilon)
- C_{r2} v_x^2`, split :math:`F_{f,x} = \gamma F_x`, :math:`F_{r,x} = (1-\gamma) F_x`
(:math:`\gamma = 0`: rear-wheel drive, :math:`\gamma = 1/2`: four-wheel drive), and the
simplified Pacejka lateral forces

.. math::
   F_{f,y} = D_f \sin(C_f \arctan(B_f \alpha_f)),\quad
   \alpha_f = \delta - \arctan\frac{v_y + l_f\omega}{\tilde v_x},\qquad
   F_{r,y} = D_r \sin(C_r \arctan(B_r \alpha_r)),\quad
   \alpha_r = \arctan\frac{l_r\omega - v_y}{\tilde v_x}.

*Low speed*: the slip angles use :math:`\tilde v_x = \operatorname{smax}(v_x, v_{min})`, a
smooth maximum :math:`\tfrac12(v_x + v_{min} + \sqrt{(v_x - v_{min})^2 + \epsilon^2})`, so the
tire model stays defined (and not too stiff for the integrator) at standstill; the rolling
resistance uses :math:`\tanh` instead of a sign.

*Parameters*: mass, inertia, axle distances, drivetrain and Pacejka coefficients of the
Kyosho dNano 1:43 car identified in A. Liniger, A. Domahidi, M. Morari,
"Optimization-based autonomous racing of 1:43 scale RC cars", Optim. Control Appl. Meth.
36(5), 2015 (the values published with the open-source MPCC implementation of that work).
They are the *ground truth* here, with a four-wheel-drive split :math:`\gamma = 1/2` (as
the paper's 4WD Mini-Z; the dNano itself is rear-driven). The *nominal* model of the
controller (paper, Sec. IV-B) assumes rear-wheel drive and over-estimates the grip (peak
tire forces :math:`D_f, D_r` scaled by 1.3 by default, see :func:`nominal_parameters`).

The parameters that differ between the two are an acados parameter vector ``p``
(:data:`PARAMETER_NAMES`), so one compiled solver serves the exact and the nominal model.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import casadi as ca
import numpy as np

__all__ = ["CarParameters", "PARAMETER_NAMES", "STATE_NAMES", "INPUT_NAMES", "CarSimulator",
           "NumericFunction", "car_ode", "slip_angles", "true_parameters", "nominal_parameters",
           "VELOCITY_STATES"]

STATE_NAMES = ("X", "Y", "psi", "vx", "vy", "omega", "T", "delta", "theta")
INPUT_NAMES = ("dT", "ddelta", "dtheta")
#: indices of (vx, vy, ω) in the state: the rows the GP residual acts on (B_d)
VELOCITY_STATES = (3, 4, 5)
#: entries of the acados parameter vector p
PARAMETER_NAMES = ("Bf", "Cf", "Df", "Br", "Cr", "Dr", "Cm1", "Cm2", "Cr0", "Cr2", "gamma")


@dataclass(frozen=True)
class CarParameters:
    """Physical parameters (SI units). Defaults: Liniger et al. (2015), 1:43 dNano car."""

    m: float = 0.041  #: mass [kg]
    Iz: float = 27.8e-6  #: yaw inertia [kg m^2]
    lf: float = 0.029  #: CoG to front axle [m]
    lr: float = 0.033  #: CoG to rear axle [m]
    Bf: float = 2.579  #: Pacejka stiffness factor, front
    Cf: float = 1.2  #: Pacejka shape factor, front
    Df: float = 0.192  #: Pacejka peak force, front [N]
    Br: float = 3.3852
    Cr: float = 1.2691
    Dr: float = 0.1737
    Cm1: float = 0.287  #: drivetrain gain [N]
    Cm2: float = 0.0545  #: drivetrain speed loss [N s/m]
    Cr0: float = 0.0518  #: rolling resistance [N]
    Cr2: float = 0.00035  #: drag [N s^2/m^2]
    gamma: float = 0.5  #: share of the drive force on the front axle (0: RWD, 0.5: 4WD)
    v_min: float = 0.2  #: lower bound of v_x in the slip angles [m/s]
    v_eps: float = 0.05  #: smoothing of that bound and of the rolling resistance [m/s]

    def vector(self) -> np.ndarray:
        """The acados parameter vector ``p`` ``(len(PARAMETER_NAMES),)``."""
        d = asdict(self)
        return np.array([d[n] for n in PARAMETER_NAMES], dtype=float)


def true_parameters() -> CarParameters:
    """Ground truth: identified Pacejka parameters, four-wheel drive."""
    return CarParameters()


def nominal_parameters(grip_factor: float = 1.3) -> CarParameters:
    """The controller's nominal model: rear-wheel drive, and the grip over-estimated: the
    peak tire forces ``D_f, D_r`` (hence the lateral force at every slip angle) scaled by
    ``grip_factor``. It expects to corner faster than the car can, brakes too late and
    runs wide."""
    p = true_parameters()
    return replace(p, gamma=0.0, Df=p.Df * grip_factor, Dr=p.Dr * grip_factor)


def _smooth_max(a, b, eps):
    return 0.5 * (a + b + ca.sqrt((a - b) ** 2 + eps**2))


def slip_angles(x, fixed: CarParameters = CarParameters()):
    """Front and rear slip angles ``(α_f, α_r)`` [rad] of state ``x`` (CasADi or numpy)."""
    vx, vy, om, delta = x[3], x[4], x[5], x[7]
    vxs = _smooth_max(vx, fixed.v_min, fixed.v_eps)
    return (delta - ca.atan((vy + fixed.lf * om) / vxs),
            ca.atan((fixed.lr * om - vy) / vxs))


def car_ode(x, u, p, fixed: CarParameters = CarParameters()):
    """``ẋ = f_c(x, u; p)`` as a CasADi expression; ``p`` ordered as :data:`PARAMETER_NAMES`
    (a CasADi symbol or a numeric vector); mass, inertia, geometry from ``fixed``."""
    Bf, Cf, Df, Br, Cr, Dr, Cm1, Cm2, Cr0, Cr2, gamma = (p[i] for i in range(11))
    m, Iz, lf, lr = fixed.m, fixed.Iz, fixed.lf, fixed.lr
    psi, vx, vy, om, T, delta = x[2], x[3], x[4], x[5], x[6], x[7]
    alpha_f, alpha_r = slip_angles(x, fixed)
    Ffy = Df * ca.sin(Cf * ca.atan(Bf * alpha_f))
    Fry = Dr * ca.sin(Cr * ca.atan(Br * alpha_r))
    Fx = (Cm1 - Cm2 * vx) * T - Cr0 * ca.tanh(vx / fixed.v_eps) - Cr2 * vx * vx
    Ffx, Frx = gamma * Fx, (1 - gamma) * Fx
    cd, sd = ca.cos(delta), ca.sin(delta)
    return ca.vertcat(
        vx * ca.cos(psi) - vy * ca.sin(psi),
        vx * ca.sin(psi) + vy * ca.cos(psi),
        om,
        (Frx + Ffx * cd - Ffy * sd + m * vy * om) / m,
        (Fry + Ffx * sd + Ffy * cd - m * vx * om) / m,
        (lf * (Ffy * cd + Ffx * sd) - lr * Fry) / Iz,
        u[0],
        u[1],
        u[2],
    )


def rk4_function(dt: float, steps: int, fixed: CarParameters = CarParameters(),
                 name: str = "car_rk4") -> ca.Function:
    """CasADi function ``(x (9,), u (3,), p (11,)) -> x⁺`` of ``steps`` RK4 steps over ``dt``."""
    x, u, p = ca.SX.sym("x", 9), ca.SX.sym("u", 3), ca.SX.sym("p", 11)
    f = ca.Function("f", [x, u, p], [car_ode(x, u, p, fixed)])
    h = dt / steps
    xn = x
    for _ in range(steps):
        k1 = f(xn, u, p)
        k2 = f(xn + h / 2 * k1, u, p)
        k3 = f(xn + h / 2 * k2, u, p)
        k4 = f(xn + h * k3, u, p)
        xn = xn + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.Function(name, [x, u, p], [xn])


class NumericFunction:
    """Numerical calls of a CasADi function of dense vector arguments, ``F(a_0, ..., a_m)
    -> r_0 (n,)`` (a new array), through CasADi's call buffers (``Function.buffer``,
    CasADi >= 3.6: the arguments are copied into preallocated numpy arrays, about 6 µs
    per call instead of about 70 µs for the conversions of a plain call from Python).
    The same numbers as ``np.asarray(F(*args)).ravel()``, which it falls back to where
    there are no buffers or an argument or the result is not dense."""

    def __init__(self, F: ca.Function):
        self.function = F
        dense = all(F.sparsity_in(i).is_dense() for i in range(F.n_in())) and \
            F.sparsity_out(0).is_dense()
        self._args = [np.zeros(F.sparsity_in(i).numel()) for i in range(F.n_in())]
        self._out = np.zeros(F.sparsity_out(0).numel())
        self._trigger = None
        if dense and hasattr(F, "buffer"):
            buf, trigger = F.buffer()
            for i, a in enumerate(self._args):
                buf.set_arg(i, memoryview(a))
            buf.set_res(0, memoryview(self._out))
            self._buf, self._trigger = buf, trigger

    def __call__(self, *args) -> np.ndarray:
        if self._trigger is None or len(args) != len(self._args):
            return np.asarray(self.function(*args), dtype=float).ravel()
        for a, v in zip(self._args, args, strict=True):
            a[:] = np.asarray(v, dtype=float).reshape(-1)
        self._trigger()
        return self._out.copy()


class CarSimulator:
    """Ground-truth simulation: ``x⁺ = Φ(x, u) + w``, ``w ~ N(0, Σ_w)`` on ``(v_x, v_y, ω)``.

    ``Φ`` is ``substeps`` RK4 steps of the true dynamics over ``dt`` (finer than the
    controller's discretization); ``noise_std`` is the standard deviation of ``w`` per step
    ``(3,)``.
    """

    def __init__(self, params: CarParameters | None = None, *, dt: float = 1 / 30,
                 substeps: int = 10, noise_std=(0.01, 0.01, 0.1),
                 rng: np.random.Generator | int | None = 0):
        self.params = params or true_parameters()
        self.dt = float(dt)
        self.noise_std = np.asarray(noise_std, dtype=float).reshape(3)
        self.rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
        self._step = rk4_function(self.dt, substeps, self.params, name="car_truth")
        self._p = self.params.vector()

    def step(self, x: np.ndarray, u: np.ndarray, *, noise: bool = True) -> np.ndarray:
        """Next state ``(9,)`` from state ``x`` ``(9,)`` under input ``u`` ``(3,)``."""
        xn = np.asarray(self._step(x, u, self._p)).ravel()
        if noise:
            xn[list(VELOCITY_STATES)] += self.noise_std * self.rng.standard_normal(3)
        return xn
