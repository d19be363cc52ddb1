r"""The paper's own implementation as a benchmark peer (tool ``original-paper``).

The L4acados authors' code is *not* part of this package: it is loaded at run time from a
checkout (``--original-path``; default: the snapshot in ``../shared/vendor/l4acados-original``
next to this repository, when it exists), whose package is named ``l4acados_original``
(their ``l4acados`` renamed so it imports beside ours). It is timed as the paper timed it:
its ``ResidualLearningMPC`` with the Cython interfaces (``use_cython=True``), one
``solve()`` = one SQP-RTI iteration, with its own ``PyTorchResidualModel`` (value by one
forward pass, Jacobian by ``torch.autograd.functional.jacobian``) on the benchmark's
zero MLP, selecting ``x`` from ``z = (x, u)`` with its ``PyTorchFeatureSelector([1, 1, 0])``.

It needs an acados whose ``AcadosOcp`` has ``make_consistent`` (acados >= 0.4, e.g. v0.6.0
from source through ``ACADOS_SOURCE_DIR``), ``torch`` and ``gpytorch`` (its model package
imports both). :func:`original_paper_available` says why it cannot run, else ``None``.

Its code generation writes into the working directory and imports the generated Cython
modules by the fixed package name ``c_generated_code``: every instance is therefore built in
a folder of its own in the l4acados cache (the working directory is changed only during
construction and restored), with a model name of its own, and the previously imported
``c_generated_code`` modules are dropped from ``sys.modules`` before (acados' own
code-reuse check skips the build when the folder already holds the same problem).
"""

from __future__ import annotations

import contextlib
import functools
import importlib
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np

from l4acados._acados import acados_template, cache_root, quiet
from l4acados.errors import SolverError

from .problem import DoubleIntegratorProblem, ZeroMLP, double_integrator_ocp

__all__ = ["DEFAULT_ORIGINAL_PATH", "OriginalPaperTool", "original_paper_available"]

#: the snapshot beside a checkout of this repository (absent in an installed package)
DEFAULT_ORIGINAL_PATH = (Path(__file__).resolve().parents[4].parent / "shared" / "vendor"
                         / "l4acados-original")
PACKAGE = "l4acados_original"


@functools.cache
def _load(path: str) -> Any:
    root = Path(path).expanduser().resolve()
    if not (root / PACKAGE / "__init__.py").is_file():
        raise ImportError(f"{root} holds no package {PACKAGE!r} (expected {root / PACKAGE})")
    at = acados_template()  # our discovery puts this acados' acados_template on sys.path
    if not hasattr(at.AcadosOcp, "make_consistent"):
        raise ImportError("the paper's code calls AcadosOcp.make_consistent (acados >= 0.4); "
                          "the acados in use lacks it: set ACADOS_SOURCE_DIR to an acados "
                          ">= 0.4 built from source (e.g. v0.6.0)")
    if str(root) not in sys.path:
        sys.path.insert(0, str(root))
    with quiet():
        return importlib.import_module(PACKAGE)


def original_paper_available(path: str | os.PathLike | None = None) -> str | None:
    """``None`` if the paper's code at ``path`` (default :data:`DEFAULT_ORIGINAL_PATH`) can
    run with the acados in use, else the reason."""
    path = DEFAULT_ORIGINAL_PATH if path is None else Path(path)
    try:
        _load(str(path))
    except Exception as exc:  # missing checkout, old acados, torch/gpytorch missing
        return f"the paper's original code is not usable ({type(exc).__name__}: {exc})"
    return None


@contextlib.contextmanager
def _output_to(log: Path):
    """Send what the build's subprocesses (make, cc) write to stdout/stderr into ``log``."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = os.dup(1), os.dup(2)
    with open(log, "ab") as fh:
        os.dup2(fh.fileno(), 1)
        os.dup2(fh.fileno(), 2)
        try:
            yield
        finally:
            sys.stdout.flush()
            sys.stderr.flush()
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            os.close(saved[0])
            os.close(saved[1])


class OriginalPaperTool:
    """The paper's ``ResidualLearningMPC`` (Cython interfaces) on the benchmark problem."""

    name = "original-paper"

    def __init__(self, problem: DoubleIntegratorProblem, hidden_layers: int, *,
                 hidden_size: int = 512, device: str = "cpu",
                 original_path: str | os.PathLike | None = None,
                 cache_dir: str | os.PathLike | None = None):
        path = DEFAULT_ORIGINAL_PATH if original_path is None else Path(original_path)
        reason = original_paper_available(path)
        if reason is not None:
            raise ImportError(reason)
        orig = _load(str(path))
        tag = f"n{problem.N}_l{hidden_layers}_h{hidden_size}_{device.replace(':', '')}"
        if problem.weights != "zero":
            tag += f"_{problem.weights}"
        # a model name of its own: the generated libraries are found by soname
        ocp = double_integrator_ocp(problem, name=f"di_paper_{tag}")
        net = ZeroMLP(hidden_layers, hidden_size, weights=problem.weights).to(device)
        selector = orig.models.PyTorchFeatureSelector([1, 1, 0], device=device)
        self.model = orig.models.PyTorchResidualModel(net, selector)
        build_dir = cache_root(cache_dir) / "original-paper" / tag
        build_dir.mkdir(parents=True, exist_ok=True)
        for mod in [m for m in sys.modules if m.split(".")[0] == "c_generated_code"]:
            del sys.modules[mod]
        path_before = list(sys.path)
        with contextlib.chdir(build_dir), quiet(), _output_to(build_dir / "build.log"):
            # build_c_code=False: acados' code-reuse check (hash of the problem) builds
            # only when the folder does not hold this problem yet
            self.mpc = orig.controllers.ResidualLearningMPC(
                ocp, problem.B_d, self.model, use_cython=True, build_c_code=False)
        sys.path[:] = [p for p in sys.path if p not in ("", ".") or p in path_before]
        self.solver = self.mpc.ocp_solver
        self.splits: list[dict[str, float]] = []

    def reset(self) -> None:
        self.solver.reset()
        self.mpc.init_last_iterate()
        self.splits = []

    def set_reference(self, yref: np.ndarray) -> None:
        for k, r in enumerate(yref):
            self.solver.cost_set(k, "yref", np.array([r, 0.0]))

    def set_x0(self, x0: np.ndarray) -> None:
        self.solver.constraints_set(0, "lbx", x0)
        self.solver.constraints_set(0, "ubx", x0)

    def iterate(self) -> None:
        status = self.mpc.solve()  # nlp_solver_max_iter = 1: one SQP-RTI iteration
        if status != 0:
            raise SolverError(status, where="original-paper")

    def record(self) -> None:
        self.splits.append({"time_residual_model": float(self.mpc.time_residual[0])})

    def u0(self) -> np.ndarray:
        return self.solver.get(0, "u")
