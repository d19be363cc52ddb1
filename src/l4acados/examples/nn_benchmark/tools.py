r"""The tools under comparison, behind one small interface, and the closed-loop harness.

Every tool solves the problem of :mod:`.problem` with SQP-RTI; one *iteration* is the
preparation phase followed by the feedback phase (for the residual-model tools the
preparation includes reading the iterate, the batched network call and setting the
parameters). :func:`run_closed_loops` drives all tools in lockstep: at step ``i`` each tool
gets the same reference, its own current plant state as :math:`\bar x_0`, and one timed
iteration; its first input then moves its plant. Running them interleaved exposes every
tool to the same background load.

Tools (``name``):

- ``l4casadi``: ``l4casadi.L4CasADi`` network inside the CasADi right-hand side; the acados
  solver links the library L4CasADi generated (its own acados examples' way);
- ``ours-embedded`` / ``ours-external``: :class:`ResidualLearningMPC` with a
  :class:`PyTorchResidualModel`;
- ``original-replica``: :class:`.original.OriginalLoopMPC`, a ctypes replica of the paper's
  per-stage loop (the paper's own code is ``original-paper``, :mod:`.original_paper`);
- ``ours-vmap`` (only on request): ``ours-embedded`` with the model's Jacobian from
  ``vmap(jacrev)`` (eager) instead of the default compiled batch-wide reverse mode;
- ``ours-eager`` (only on request): ``ours-embedded`` with the eager batch-wide reverse
  mode (``compile="eager"``), to show what the compiled path gains.
"""

from __future__ import annotations

import ctypes
import dataclasses
import functools
import os
import time
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from l4acados._acados import cache_root
from l4acados.build import build_ocp_solver
from l4acados.errors import L4acadosError, SolverError
from l4acados.models.base import ResidualModel

from .original import OriginalLoopMPC
from .problem import DoubleIntegratorProblem, ZeroMLP, double_integrator_ocp

__all__ = ["L4CasADiTool", "LoopResult", "OriginalTool",
           "OursTool", "PeerMissingError", "Tool", "TrajectoryMismatchError", "check_trajectories",
           "l4casadi_available", "measure_floor", "mlp_residual_model", "run_closed_loops"]


class TrajectoryMismatchError(L4acadosError, RuntimeError):
    """Two tools produced different closed-loop trajectories for the same problem."""


class PeerMissingError(L4acadosError, ImportError):
    """A comparison peer (``l4casadi``) is not installed."""


class Tool(Protocol):
    name: str

    def reset(self) -> None: ...
    def set_reference(self, yref: np.ndarray) -> None: ...
    def set_x0(self, x0: np.ndarray) -> None: ...
    def iterate(self) -> None: ...
    def record(self) -> None: ...
    def u0(self) -> np.ndarray: ...


def _set_stage_references(solver: Any, yref: np.ndarray) -> None:
    for k, r in enumerate(yref):
        solver.cost_set(k, "yref", np.array([r, 0.0]))


@functools.cache
def l4casadi_available() -> str | None:
    """``None`` if ``l4casadi`` imports, else the reason (with the install command)."""
    try:
        import l4casadi  # noqa: F401
    except Exception as exc:  # ImportError, or its libtorch failing to load
        return (f"l4casadi is not installed ({type(exc).__name__}: {exc}); install it with "
                f"`make l4casadi` (scripts/install_l4casadi.sh .venv/bin/python)")
    return None


@functools.cache
def _l4casadi_function(hidden_layers: int, hidden_size: int, device: str, build_dir: str,
                       weights: str = "zero"):
    """One built ``L4CasADi`` network per (layers, device) and process (its library has a
    fixed name and must be loaded once)."""
    import casadi as ca
    import l4casadi as l4c

    name = f"l4c_mlp{hidden_layers}x{hidden_size}_{device.replace(':', '')}"
    if weights != "zero":
        name += f"_{weights}"
    net = ZeroMLP(hidden_layers, hidden_size, weights=weights)
    fun = l4c.L4CasADi(net, name=name, device=device, build_dir=str(Path(build_dir) / name))
    with warnings.catch_warnings():
        # L4CasADi's TorchScript export triggers torch.jit deprecation notes: not ours to fix
        warnings.filterwarnings("ignore", category=DeprecationWarning, module=r"torch\.jit")
        warnings.filterwarnings("ignore", message="The TorchScript type system")
        fun(ca.MX.sym("x", 1, 2))  # builds the library (TorchScript traces + C++ wrapper)
    lib = Path(fun.shared_lib_dir) / f"lib{name}.so"
    # the generated acados solver links it by soname; load it first so the loader finds it
    ctypes.CDLL(str(lib), mode=ctypes.RTLD_GLOBAL)
    return fun


class L4CasADiTool:
    """acados + L4CasADi: the network is part of the CasADi model acados differentiates."""

    name = "l4casadi"

    def __init__(self, problem: DoubleIntegratorProblem, hidden_layers: int, *,
                 hidden_size: int = 512, device: str = "cpu",
                 cache_dir: str | os.PathLike | None = None, use_cython: bool = True):
        reason = l4casadi_available()
        if reason is not None:
            raise PeerMissingError(reason)
        build_dir = cache_root(cache_dir) / "l4casadi"
        fun = _l4casadi_function(hidden_layers, hidden_size, device, str(build_dir),
                                 problem.weights)
        ocp = double_integrator_ocp(problem, name=f"di_l4c{hidden_layers}",
                                    learned=fun, external_lib=(fun.shared_lib_dir, fun.name))
        self.solver, self.build_info = build_ocp_solver(ocp, use_cython=use_cython,
                                                        cache_dir=cache_dir)

    def reset(self) -> None:
        self.solver.reset()

    def set_reference(self, yref: np.ndarray) -> None:
        _set_stage_references(self.solver, yref)

    def set_x0(self, x0: np.ndarray) -> None:
        self.solver.constraints_set(0, "lbx", x0)
        self.solver.constraints_set(0, "ubx", x0)

    def record(self) -> None:
        pass

    def iterate(self) -> None:
        s = self.solver
        s.options_set("rti_phase", 1)
        status = s.solve()
        if status not in (0, 5):
            raise SolverError(status, where="L4CasADi preparation")
        s.options_set("rti_phase", 2)
        status = s.solve()
        if status != 0:
            raise SolverError(status, where="L4CasADi feedback")

    def u0(self) -> np.ndarray:
        return self.solver.get(0, "u")


def mlp_residual_model(hidden_layers: int, *, hidden_size: int = 512, device: str = "cpu",
                       jacobian: str = "auto", compile: str = "auto",  # noqa: A002
                       weights: str = "zero"):
    """The benchmark network as a :class:`PyTorchResidualModel` of ``z = (x, u)``:
    ``g(z) = NN(x)``, ``(N, 3) -> (N, 1)``."""
    from l4acados.models.features import FeatureSelector
    from l4acados.models.pytorch import PyTorchResidualModel

    net = ZeroMLP(hidden_layers, hidden_size, weights=weights).to(device)
    # the network sees the state x = z[:2] only
    selector = FeatureSelector(np.array([0, 1]), nz=3)
    return PyTorchResidualModel(net, feature_selector=selector, device=device,
                                jacobian=jacobian, compile=compile)


class OursTool:
    """:class:`ResidualLearningMPC` (``linearization="embedded"`` or ``"external"``)."""

    def __init__(self, problem: DoubleIntegratorProblem, model: ResidualModel, mode: str, *,
                 cache_dir: str | os.PathLike | None = None, name: str | None = None,
                 nominal_sensitivities: str = "integrator"):
        from l4acados.controllers.residual_learning_mpc import ResidualLearningMPC

        self.name = name or f"ours-{mode}"
        self.model = model
        ocp = double_integrator_ocp(problem, name="di_nominal")
        self.mpc = ResidualLearningMPC(ocp, problem.B_d, model, linearization=mode,
                                       cache_dir=cache_dir,
                                       nominal_sensitivities=nominal_sensitivities)
        #: per iteration: the ``time_*`` fields of ``get_stats()`` [s]
        self.splits: list[dict[str, float]] = []

    def reset(self) -> None:
        self.mpc.solver.reset()
        self.splits = []

    def set_reference(self, yref: np.ndarray) -> None:
        _set_stage_references(self.mpc, yref)

    def set_x0(self, x0: np.ndarray) -> None:
        self.mpc.constraints_set(0, "lbx", x0)
        self.mpc.constraints_set(0, "ubx", x0)

    def iterate(self) -> None:
        self.mpc.preparation()
        self.mpc.feedback()

    def record(self) -> None:
        st = self.mpc.get_stats()
        self.splits.append({k: float(v) for k, v in st.items() if k.startswith("time_")})

    def u0(self) -> np.ndarray:
        return self.mpc.get(0, "u")


class OriginalTool:
    """The paper's original per-stage loop (:class:`.original.OriginalLoopMPC`)."""

    name = "original-replica"

    def __init__(self, problem: DoubleIntegratorProblem, model: ResidualModel, *,
                 cache_dir: str | os.PathLike | None = None):
        ocp = double_integrator_ocp(problem, name="di_nominal")
        self.mpc = OriginalLoopMPC(ocp, problem.B_d, model, cache_dir=cache_dir)
        #: per iteration: seconds in the model and in acados' OCP solver
        self.splits: list[dict[str, float]] = []

    def reset(self) -> None:
        self.mpc.solver.reset()
        self.splits = []

    def set_reference(self, yref: np.ndarray) -> None:
        _set_stage_references(self.mpc.solver, yref)

    def set_x0(self, x0: np.ndarray) -> None:
        self.mpc.solver.constraints_set(0, "lbx", x0)
        self.mpc.solver.constraints_set(0, "ubx", x0)

    def iterate(self) -> None:
        self.mpc.preparation()
        self.mpc.feedback()

    def record(self) -> None:
        self.splits.append({"time_residual_model": self.mpc.time_model,
                            "time_acados": self.mpc.time_acados})

    def u0(self) -> np.ndarray:
        return self.mpc.solver.get(0, "u")


@dataclasses.dataclass
class LoopResult:
    """One tool's closed loop: per-iteration times [s] and the trajectory."""

    tool: str
    times: np.ndarray  #: (warmup + steps,) seconds per RTI iteration
    X: np.ndarray  #: (warmup + steps + 1, nx) plant states
    U: np.ndarray  #: (warmup + steps, nu) applied inputs
    warmup: int

    @property
    def measured(self) -> np.ndarray:
        """Times of the steps after the warm-up [s]."""
        return self.times[self.warmup:]


def run_closed_loops(tools: Sequence[Tool], problem: DoubleIntegratorProblem, *, steps: int,
                     warmup: int, progress=None, block: int = 1) -> dict[str, LoopResult]:
    """Closed loops of all ``tools`` in lockstep (see module docstring); with ``block > 1``
    each tool runs ``block`` consecutive steps before the next tool's turn (the same steps,
    references and results; only the order of the work differs, so that a tool's data stay
    in the caches between its own iterations, as for a controller that runs alone)."""
    if block < 1:
        raise ValueError(f"block: expected >= 1, got {block}")
    n = warmup + steps
    nx = 2
    X = {t.name: np.zeros((n + 1, nx)) for t in tools}
    U = {t.name: np.zeros((n, 1)) for t in tools}
    T = {t.name: np.zeros(n) for t in tools}
    for t in tools:
        t.reset()
        X[t.name][0] = problem.x_init
    clock = time.perf_counter
    refs = [problem.reference(i) for i in range(n)]
    for start in range(0, n, block):
        stop = min(start + block, n)
        for t in tools:
            for i in range(start, stop):
                x = X[t.name][i]
                t.set_reference(refs[i])
                t.set_x0(x)
                t0 = clock()
                t.iterate()
                T[t.name][i] = clock() - t0
                t.record()  # time splits, outside the timed region
                u = t.u0()
                U[t.name][i] = u
                X[t.name][i + 1] = problem.plant(x, u)
        if progress is not None:
            progress.update(stop - start)
    return {t.name: LoopResult(t.name, T[t.name], X[t.name], U[t.name], warmup) for t in tools}


def check_trajectories(results: dict[str, LoopResult], *, atol: float = 1e-6,
                       where: str = "") -> float:
    """Largest deviation of any tool's closed loop from the first one's; raises
    :class:`TrajectoryMismatchError` above ``atol``."""
    names = list(results)
    if len(names) < 2:
        return 0.0
    ref = results[names[0]]
    worst = 0.0
    for name in names[1:]:
        r = results[name]
        if r.X.shape != ref.X.shape or r.U.shape != ref.U.shape:
            raise TrajectoryMismatchError(
                f"{where}: expected trajectories of equal length, got {ref.X.shape} "
                f"({names[0]}) and {r.X.shape} ({name})")
        dev = float(max(np.max(np.abs(r.X - ref.X)), np.max(np.abs(r.U - ref.U))))
        if not np.isfinite(dev) or dev > atol:
            step = int(np.argmax(np.max(np.abs(r.X[1:] - ref.X[1:]), axis=1)
                                 + np.abs(r.U - ref.U)[:, 0]))
            raise TrajectoryMismatchError(
                f"{where}: closed loops of {names[0]!r} and {name!r} disagree: expected max "
                f"|difference| <= {atol:g}, got {dev:.3e} (largest at step {step}); the tools "
                f"do not solve the same problem")
        worst = max(worst, dev)
    return worst


def measure_floor(tool: OursTool, *, repeats: int) -> dict[str, float]:
    """The floor of one iteration of ``tool``, measured apart from it: the batched model
    call alone (on the current iterate) plus acados' own preparation and QP (on the same
    solver, parameters already set). Means, medians and minima in seconds."""
    mpc = tool.mpc
    X, U = mpc.get_solution()
    Z = np.hstack([X[:-1], U])
    clock = time.perf_counter
    t_model = np.empty(repeats)
    t_acados = np.empty(repeats)
    s = mpc.solver
    for i in range(repeats):
        t0 = clock()
        tool.model.evaluate(Z, jacobian=True)
        t1 = clock()
        s.options_set("rti_phase", 1)
        s.solve()
        s.options_set("rti_phase", 2)
        s.solve()
        t_acados[i] = clock() - t1
        t_model[i] = t1 - t0
    out = {}
    for stat, f in (("mean", np.mean), ("median", np.median), ("min", np.min)):
        out[f"model_{stat}"] = float(f(t_model))
        out[f"acados_{stat}"] = float(f(t_acados))
        out[f"floor_{stat}"] = out[f"model_{stat}"] + out[f"acados_{stat}"]
    # the plain names are the means (as before)
    out.update(model=out["model_mean"], acados=out["acados_mean"], floor=out["floor_mean"])
    return out
