"""How the batched controller talks to ``n_batch`` solver instances (two interchangeable ways).

Both hold the stage parameters of all instances, ``params (n_batch, N+1, np)``, and offer

- ``read(active) -> Z (len(active), N, nz)``: the iterates ``[x_k, u_k]_{k<N}``;
- ``write_params(active)``: ``params[active, :N]`` into the solvers;
- ``phase(active, rti_phase) -> status (len(active),)``: acados' preparation (1) or
  feedback (2) of those instances;
- ``set_x0(X0)``, ``get(stage, field) -> (n_batch, dim)``, ``solution(nx, nu)`` and
  ``set_batched(stage, field, values) -> bool`` for whole-batch data;
- ``solvers``: the per-instance acados solvers (for per-instance setters and getters).

:class:`ListBackend` (any acados): one compiled solver instance per problem; the exchange is
one C call per instance through the l4acados custom update (:mod:`l4acados._exchange`).
:class:`BatchSolverBackend` (acados with ``AcadosOcpBatchSolver``): ``get_flat``/``set_flat``
move iterates and parameters of all instances in one C call each, and a phase of all
instances is one ``solve`` (OpenMP over instances, ``num_threads``). When only some instances
are active (others failed or, in SQP, converged), their own solvers run one by one, so an
inactive instance is never stepped.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from l4acados._exchange import CMD_READ_ITERATE, CMD_SET_PARAMS
from l4acados._output import capture
from l4acados.errors import ExchangeError

__all__ = ["BatchSolverBackend", "ListBackend"]


class ListBackend:
    """A list of solvers and one exchange buffer row per instance."""

    name = "list"

    def __init__(self, solvers: list[Any], N: int, nx: int, nu: int, np_total: int):
        self.solvers = tuple(solvers)
        n = len(self.solvers)
        self.N, self.nz, self.np_total = N, nx + nu, np_total
        self._zbuf = np.zeros((n, 2 + N * self.nz))
        self._zbuf[:, 0] = CMD_READ_ITERATE
        self._pbuf = np.zeros((n, 2 + (N + 1) * np_total))
        self._pbuf[:, 0] = CMD_SET_PARAMS
        #: (n_batch, N+1, np), a view into the exchange buffers
        self.params = self._pbuf[:, 2:].reshape(n, N + 1, np_total)

    def read(self, active: np.ndarray) -> np.ndarray:
        zb, solvers = self._zbuf, self.solvers
        for i in active.tolist():
            row = zb[i]
            row[1] = 1.0
            solvers[i].custom_update(row)
            if row[1] != 0.0:
                raise ExchangeError(f"l4acados exchange (read iterate) of instance {i} failed "
                                    f"with status {row[1]}")
        if active.size == zb.shape[0]:
            return zb[:, 2:].reshape(active.size, self.N, self.nz)
        return zb[active, 2:].reshape(active.size, self.N, self.nz)

    def write_params(self, active: np.ndarray) -> None:
        if not self.np_total:
            return
        pb, solvers = self._pbuf, self.solvers
        for i in active.tolist():
            row = pb[i]
            row[1] = 1.0
            solvers[i].custom_update(row)
            if row[1] != 0.0:
                raise ExchangeError(f"l4acados exchange (set parameters) of instance {i} "
                                    f"failed with status {row[1]}")

    def phase(self, active: np.ndarray, rti_phase: int) -> np.ndarray:
        solvers, out = self.solvers, []
        capture.begin()  # acados' C output -> l4acados._output
        try:
            for i in active.tolist():
                s = solvers[i]
                s.options_set("rti_phase", rti_phase)
                out.append(s.solve())
        finally:
            capture.end()
        status = np.array(out, dtype=int)
        if status.any():
            capture.poll()
        return status

    def set_num_threads(self, num_threads: int) -> None:
        return None

    def set_x0(self, X0: np.ndarray) -> None:
        for s, x in zip(self.solvers, X0, strict=True):
            s.set(0, "lbx", x)
            s.set(0, "ubx", x)

    def get(self, stage: int, field: str) -> np.ndarray:
        return np.array([s.get(stage, field) for s in self.solvers])

    def solution(self, nx: int, nu: int) -> tuple[np.ndarray, np.ndarray]:
        n, N = len(self.solvers), self.N
        X = np.empty((n, N + 1, nx))
        U = np.empty((n, N, nu))
        for i, s in enumerate(self.solvers):
            for k in range(N + 1):
                X[i, k] = s.get(k, "x")
                if k < N:
                    U[i, k] = s.get(k, "u")
        return X, U

    def set_batched(self, stage: int, field: str, values: np.ndarray) -> bool:
        return False  # the controller sets instance by instance


class BatchSolverBackend:
    """acados' ``AcadosOcpBatchSolver``: one C call per exchange and per phase."""

    name = "batch"

    def __init__(self, batch_solver: Any, N: int, nx: int, nu: int, np_total: int):
        self.batch_solver = batch_solver
        self.solvers = tuple(batch_solver.ocp_solvers)
        n = len(self.solvers)
        self.n, self.N, self.nx, self.nu, self.np_total = n, N, nx, nu, np_total
        self.params = np.zeros((n, N + 1, np_total))

    def read(self, active: np.ndarray) -> np.ndarray:
        bs, N, nx, nu = self.batch_solver, self.N, self.nx, self.nu
        X = bs.get_flat("x", self.n)[:, :N * nx].reshape(self.n, N, nx)
        U = bs.get_flat("u", self.n).reshape(self.n, N, nu)
        return np.concatenate([X[active], U[active]], axis=2)

    def write_params(self, active: np.ndarray) -> None:
        # all instances in one call; the inactive ones get their unchanged parameters
        if self.np_total:
            self.batch_solver.set_flat("p", self.params.reshape(self.n, -1))

    def phase(self, active: np.ndarray, rti_phase: int) -> np.ndarray:
        for i in active:
            self.solvers[i].options_set("rti_phase", rti_phase)
        capture.begin()  # acados' C output -> l4acados._output
        try:
            if active.size == self.n:
                self.batch_solver.solve(self.n)
                status = np.asarray(self.batch_solver.status, dtype=int)
            else:
                status = np.array([int(self.solvers[i].solve()) for i in active], dtype=int)
        finally:
            capture.end()
        if status.any():
            capture.poll()
        return status

    def set_num_threads(self, num_threads: int) -> None:
        self.batch_solver.num_threads_in_batch_solve = int(num_threads)

    def set_x0(self, X0: np.ndarray) -> None:
        self.batch_solver.constraints_set(0, "lbx", X0)
        self.batch_solver.constraints_set(0, "ubx", X0)

    def get(self, stage: int, field: str) -> np.ndarray:
        return self.batch_solver.get(stage, field, self.n)

    def solution(self, nx: int, nu: int) -> tuple[np.ndarray, np.ndarray]:
        bs, n, N = self.batch_solver, self.n, self.N
        return (bs.get_flat("x", n).reshape(n, N + 1, nx),
                bs.get_flat("u", n).reshape(n, N, nu))

    def set_batched(self, stage: int, field: str, values: np.ndarray) -> bool:
        if field in _BATCH_CONSTRAINT_FIELDS:
            self.batch_solver.constraints_set(stage, field, values)
            return True
        if field in _BATCH_OUT_FIELDS:
            self.batch_solver.set(stage, field, values)
            return True
        return False


_BATCH_CONSTRAINT_FIELDS = ("lbx", "ubx", "lbu", "ubu", "lg", "ug", "lh", "uh")
_BATCH_OUT_FIELDS = ("x", "u", "pi", "lam", "sl", "su")

