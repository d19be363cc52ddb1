r"""How the engine talks to its ``n`` solver instances (three interchangeable ways).

Every backend holds, for all instances,

- ``iterate (n, N nz + nx)``: ``[x_0, u_0, ..., x_{N-1}, u_{N-1}, x_N]`` per instance, the
  layout the C exchange writes (:mod:`l4acados._exchange`), so that ``Z (n, N, nz)``,
  ``X (n, N+1, nx)`` and ``U (n, N, nu)`` are views of it;
- ``params (n, N+1, np)``: the stage parameters;

and offers ``read(active)`` (iterates into ``iterate``), ``prepare(active, terminal)``
(parameters of stages ``k < N``, or ``k <= N`` with ``terminal``, into the solvers, then
acados' preparation phase; returns the statuses), ``feedback(active)`` (the QP phase;
statuses), with ``active`` an index array or ``None`` for all. **The solver phases are
called in exactly one place per backend**: ``_phase``.

:class:`SingleBackend` (``n = 1``): one exchange call reads the iterate, one writes the
parameters *and* runs the preparation, one runs the feedback: three Python→C calls per
iteration. :class:`ListBackend` (any acados): the same per instance, on a list of solvers.
:class:`BatchSolverBackend` (acados' ``AcadosOcpBatchSolver``): ``get_flat``/``set_flat``
and one batched ``solve`` per phase for all instances (OpenMP over ``num_threads``); subsets
run their own solvers one by one, so an inactive instance is never stepped.

Every exchange call goes through :func:`l4acados._exchange.exchange_call` (a direct call
of the C function).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from l4acados._exchange import (
    CMD_FEEDBACK,
    CMD_GET_U0,
    CMD_PREPARE,
    CMD_READ_ITERATE,
    CMD_SET_PARAMS,
    CMD_SET_PARAMS_PREPARE,
    CMD_SET_X0,
    QP_UNCONVERGED,
    READ_NONFINITE,
    exchange_call,
)
from l4acados._output import capture
from l4acados._setters import field_width
from l4acados.errors import ExchangeError

__all__ = ["BatchSolverBackend", "ListBackend", "SingleBackend"]


def _fail(i: int, what: str, status: float) -> ExchangeError:
    return ExchangeError(f"l4acados exchange ({what}) of instance {i} failed with status "
                         f"{status}")


class ListBackend:
    """A list of solvers, one exchange buffer row per instance."""

    name = "list"

    def __init__(self, solvers: list[Any], N: int, nx: int, nu: int, np_total: int):
        self.solvers = tuple(solvers)
        n = self.n = len(self.solvers)
        self.N, self.nx, self.nz, self.np_total = N, nx, nx + nu, np_total
        L = N * self.nz + nx
        self._zbuf = np.zeros((n, 2 + L))
        self._zbuf[:, 0] = CMD_READ_ITERATE
        self._pbuf = np.zeros((n, 2 + (N + 1) * np_total))
        self._fbuf = np.zeros((n, 4))  # [cmd, status, qp_status, qp_iter] (after 22)
        self._fbuf[:, 0] = CMD_FEEDBACK
        self._x0buf = np.zeros((n, 2 + max(nx, nu)))
        self.iterate = self._zbuf[:, 2:]
        self.params = self._pbuf[:, 2:].reshape(n, N + 1, np_total)
        self.nu = nu
        self._calls = {id(buf): [exchange_call(s, row) for s, row in zip(self.solvers, buf,
                                                                           strict=True)]
                       for buf in (self._zbuf, self._pbuf, self._fbuf, self._x0buf)}
        self._x0_exchange = [True] * n

    def _command(self, terminal: bool) -> float:
        if not self.np_total:
            return CMD_PREPARE
        return CMD_SET_PARAMS_PREPARE + (1.0 if terminal else 0.0)

    def read(self, active: np.ndarray | None) -> None:
        zb, calls = self._zbuf, self._calls[id(self._zbuf)]
        for i in range(self.n) if active is None else active.tolist():
            row = zb[i]
            row[1] = 1.0
            calls[i]()
            if row[1] != 0.0 and row[1] != READ_NONFINITE:  # (non-finite: the model's check)
                raise _fail(i, "read iterate", row[1])

    def prepare(self, active: np.ndarray | None, terminal: bool) -> np.ndarray:
        return self._phase(self._pbuf, self._command(terminal), active)

    def feedback(self, active: np.ndarray | None) -> np.ndarray:
        return self._phase(self._fbuf, CMD_FEEDBACK, active)

    def phase(self, active: np.ndarray | None, rti_phase: int) -> np.ndarray:
        """acados' phase alone (no parameters written)."""
        return self._phase(self._fbuf, CMD_PREPARE - 1.0 + rti_phase, active)

    def _phase(self, buf: np.ndarray, cmd: float, active: np.ndarray | None) -> np.ndarray:
        """The one place where this backend runs solver phases (through the exchange)."""
        idx = range(self.n) if active is None else active.tolist()
        calls, out = self._calls[id(buf)], []
        capture.begin()  # acados' C output -> l4acados._output
        try:
            for i in idx:
                row = buf[i]
                row[0], row[1] = cmd, -9.0
                calls[i]()
                st = row[1]
                if st < 0.0:
                    raise _fail(i, f"command {cmd}", st)
                out.append(int(st - QP_UNCONVERGED if st >= QP_UNCONVERGED else st))
        finally:
            capture.end()
        status = np.array(out, dtype=int)
        if status.any():
            capture.poll()
        return status

    def write_params(self, i: int, terminal: bool = True) -> None:
        """Instance ``i``'s parameters into its solver (no phase)."""
        row = self._pbuf[i]
        row[0], row[1] = CMD_SET_PARAMS + (1.0 if terminal else 0.0), 1.0
        if self.np_total:
            self._calls[id(self._pbuf)][i]()
            if row[1] != 0.0:
                raise _fail(i, "set parameters", row[1])

    def set_num_threads(self, num_threads: int) -> None:
        return None

    def set_x0(self, X0: np.ndarray) -> None:
        """``lbx = ubx = X0[i]`` at stage 0 of every instance ``i`` (``X0 (n, nx)``), through
        the exchange; where stage 0 does not bound every state, acados' ``set`` (which then
        raises acados' own error, as before)."""
        buf, calls, nx = self._x0buf, self._calls[id(self._x0buf)], self.nx
        for i, x in enumerate(X0):
            if self._x0_exchange[i]:
                row = buf[i]
                row[0], row[1] = CMD_SET_X0, 1.0
                row[2:2 + nx] = x
                calls[i]()
                if row[1] == 0.0:
                    continue
                if row[1] != -2.0:
                    raise _fail(i, "set x0", row[1])
                self._x0_exchange[i] = False  # nbx_0 != nx: acados' set from now on
            s = self.solvers[i]
            s.set(0, "lbx", x)
            s.set(0, "ubx", x)

    def u0(self) -> np.ndarray:
        """``u_0`` of every instance (``(n, nu)``, a new array), through the exchange."""
        buf, calls, nu = self._x0buf, self._calls[id(self._x0buf)], self.nu
        out = np.empty((self.n, nu))
        for i in range(self.n):
            row = buf[i]
            row[0], row[1] = CMD_GET_U0, 1.0
            calls[i]()
            if row[1] != 0.0:
                raise _fail(i, "get u0", row[1])
            out[i] = row[2:2 + nu]
        return out

    def get(self, stage: int, field: str) -> np.ndarray:
        if stage == 0 and field == "u" and self.nu:
            return self.u0()  # the exchange (same values as acados' get)
        return np.array([s.get(stage, field) for s in self.solvers])

    def width(self, stage: int, field: str) -> int | None:
        """The length acados gives the vector ``field`` at ``stage`` (``None``: unknown
        here, acados' setters check it)."""
        return field_width(self.solvers[0], stage, field)

    def set_batched(self, stage: int, field: str, values: np.ndarray) -> bool:
        return False  # the controller sets instance by instance


class SingleBackend(ListBackend):
    """One solver: the exchange calls of :class:`ListBackend` on 1-D buffers, no loops (the
    engine's single path calls :meth:`read1`, :meth:`phase_calls` and reads
    :attr:`last_qp`)."""

    name = "single"

    def __init__(self, solver: Any, N: int, nx: int, nu: int, np_total: int):
        super().__init__([solver], N, nx, nu, np_total)
        self.solver = solver
        self._z1, self._p1, self._f1 = self._zbuf[0], self._pbuf[0], self._fbuf[0]
        self._z1mv = memoryview(self._z1)
        #: ``(qp_status, qp_iter)`` of the last feedback's QP (written by the exchange)
        self.last_qp = self._f1[2:4]
        self._read_call = self._calls[id(self._zbuf)][0]
        self._prepare_call = self._calls[id(self._pbuf)][0]
        self._feedback_call = self._calls[id(self._fbuf)][0]
        fb = self._phase_call(self._f1, CMD_FEEDBACK, self._feedback_call)
        self._phases = tuple((self._phase_call(self._p1, self._command(t), self._prepare_call),
                              fb) for t in (False, True))

    def read1(self) -> bool:
        """The iterate into ``iterate``; whether every entry of ``Z`` is finite."""
        b = self._z1mv
        b[1] = 1.0
        self._read_call()
        r = b[1]
        if r == 0.0:
            return True
        if r != READ_NONFINITE:
            raise _fail(0, "read iterate", r)
        return False

    def feedback1(self) -> int:
        """The QP phase: acados' status, plus ``QP_UNCONVERGED`` when the QP's status (in
        :attr:`last_qp`) is not 0."""
        return self._phases[False][1]()

    def phase_calls(self, terminal: bool) -> tuple[Callable[[], int], Callable[[], int]]:
        """Parameters + preparation (stages ``k <= N`` with ``terminal``) and
        :meth:`feedback1` as calls without arguments returning the status (the engine's
        single path; no Python frame between the caller and the phase)."""
        return self._phases[terminal]

    def _phase_call(self, b: np.ndarray, cmd: float, call: Callable[[], int]
                    ) -> Callable[[], int]:
        """The one place where this backend runs solver phases (through the exchange): a
        call without arguments that runs command ``cmd`` on ``b`` and returns its status
        (0 at once when it is 0)."""
        b = memoryview(b)  # (its items: Python floats, cheaper than numpy's scalars)

        def phase() -> int:
            b[0], b[1] = cmd, -9.0
            capture.begin()  # acados' C output -> l4acados._output
            try:
                call()
            finally:
                capture.end()
            status = b[1]
            if status == 0.0:
                return 0
            if status < 0.0:
                raise _fail(0, f"command {cmd}", status)
            if status != QP_UNCONVERGED:  # (acados' status is not 0)
                capture.poll()
            return int(status)

        return phase

    def set_x0(self, X0: np.ndarray) -> None:
        if not self._x0_exchange[0]:
            super().set_x0(X0)
            return
        b = self._x0buf[0]
        b[0], b[1] = CMD_SET_X0, 1.0
        b[2:2 + self.nx] = X0[0]
        self._calls[id(self._x0buf)][0]()
        if b[1] != 0.0:
            super().set_x0(X0)  # nbx_0 != nx: acados' set (or the exchange's error)


class BatchSolverBackend:
    """acados' ``AcadosOcpBatchSolver``: one C call per exchange and per phase."""

    name = "batch"

    def __init__(self, batch_solver: Any, N: int, nx: int, nu: int, np_total: int):
        self.batch_solver = batch_solver
        self.solvers = tuple(batch_solver.ocp_solvers)
        n = self.n = len(self.solvers)
        self.N, self.nx, self.nu, self.np_total = N, nx, nu, np_total
        self.iterate = np.zeros((n, N * (nx + nu) + nx))
        self.params = np.zeros((n, N + 1, np_total))
        it = self.iterate[:, :N * (nx + nu)].reshape(n, N, nx + nu)
        self._x, self._u = it[:, :, :nx], it[:, :, nx:]
        self._xN = self.iterate[:, N * (nx + nu):]

    def read(self, active: np.ndarray | None) -> None:
        bs, n, N, nx = self.batch_solver, self.n, self.N, self.nx
        X = bs.get_flat("x", n).reshape(n, N + 1, nx)
        self._x[:] = X[:, :N]
        self._xN[:] = X[:, N]
        self._u[:] = bs.get_flat("u", n).reshape(n, N, self.nu)

    def prepare(self, active: np.ndarray | None, terminal: bool) -> np.ndarray:
        # all instances in one call; the inactive ones get their unchanged parameters
        if self.np_total:
            self.batch_solver.set_flat("p", self.params.reshape(self.n, -1))
        return self._phase(active, 1)

    def feedback(self, active: np.ndarray | None) -> np.ndarray:
        return self._phase(active, 2)

    def phase(self, active: np.ndarray | None, rti_phase: int) -> np.ndarray:
        return self._phase(active, rti_phase)

    def _phase(self, active: np.ndarray | None, rti_phase: int) -> np.ndarray:
        """The one place where this backend runs solver phases."""
        idx = range(self.n) if active is None else active
        for i in idx:
            self.solvers[i].options_set("rti_phase", rti_phase)
        capture.begin()  # acados' C output -> l4acados._output
        try:
            if active is None or active.size == self.n:
                self.batch_solver.solve(self.n)
                status = np.asarray(self.batch_solver.status, dtype=int)
            else:
                status = np.array([int(self.solvers[i].solve()) for i in active], dtype=int)
        finally:
            capture.end()
        if status.any():
            capture.poll()
        return status

    def write_params(self, i: int, terminal: bool = True) -> None:
        s = self.solvers[i]
        for k in range(self.N + 1):
            s.set(k, "p", self.params[i, k])

    def set_num_threads(self, num_threads: int) -> None:
        self.batch_solver.num_threads_in_batch_solve = int(num_threads)

    def set_x0(self, X0: np.ndarray) -> None:
        self.batch_solver.constraints_set(0, "lbx", X0)
        self.batch_solver.constraints_set(0, "ubx", X0)

    def get(self, stage: int, field: str) -> np.ndarray:
        return self.batch_solver.get(stage, field, self.n)

    width = ListBackend.width  # (acados' batched setters end the process on a wrong one)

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
