"""Thread limits applied inside a model call (``threads=`` of the GPyTorch residual).

:class:`ThreadLimit` sets every BLAS library loaded in the process (numpy's and scipy's
OpenBLAS are separate libraries, both are limited) and, if torch is loaded, torch's
intra-op pool to ``n`` threads for the duration of a ``with`` block, and restores the
previous numbers afterwards. The libraries are found once, through ``threadpoolctl``, at
the first use (finding them costs about 0.4 ms; a call then costs about 1 µs per library,
plus 2 µs per library whose number actually changes).
"""

from __future__ import annotations

import sys
from typing import Any

__all__ = ["ThreadLimit"]


class ThreadLimit:
    """Context manager: ``n`` BLAS (and torch) threads inside, or no change for
    ``n=None``. Re-entrant: nested blocks of the same instance leave the settings to the
    outermost one."""

    def __init__(self, n: int | None):
        if n is not None and (isinstance(n, bool) or not isinstance(n, int) or n < 1):
            raise ValueError(f"threads: expected None or a positive integer, got {n!r}")
        self.n = n
        self._libs: list[Any] | None = None
        self._getters: list[Any] | None = None  # (settled) the libraries' thread getters
        self._saved: list[tuple[Any, int]] = []
        self._torch_saved: int | None = None
        self._depth = 0

    def __getstate__(self) -> dict:
        # the controllers hold the libraries' ctypes handles (not picklable): a copy
        # (pickle, deepcopy) finds them again at its first use, outside any block
        state = self.__dict__.copy()
        state.update(_libs=None, _getters=None, _saved=[], _torch_saved=None, _depth=0)
        return state

    def libraries(self) -> list[Any]:
        """The ``threadpoolctl`` controllers of the BLAS libraries this limit sets."""
        if self._libs is None:
            from threadpoolctl import ThreadpoolController

            self._libs = [c for c in ThreadpoolController().lib_controllers
                          if c.user_api == "blas"]
        return self._libs

    def settled(self) -> bool:
        """Whether a ``with`` block would change nothing now: no limit, inside a block
        already, or every library (and torch, if loaded) at ``n`` threads. Reads the
        numbers through the libraries' own getters (found once), cheaper than entering."""
        n = self.n
        if n is None or self._depth:
            return True
        getters = self._getters
        if getters is None:
            getters = self._getters = [_getter(lib) for lib in self.libraries()]
        for get in getters:
            if get() != n:
                return False
        torch = sys.modules.get("torch")
        return torch is None or torch.get_num_threads() == n

    def __enter__(self) -> ThreadLimit:
        n = self.n
        self._depth += 1
        if n is None or self._depth > 1:
            return self
        saved = self._saved
        for lib in self.libraries():
            old = lib.get_num_threads()
            if old != n:
                lib.set_num_threads(n)
                saved.append((lib, old))
        torch = sys.modules.get("torch")
        if torch is not None:
            old = torch.get_num_threads()
            if old != n:
                torch.set_num_threads(n)
                self._torch_saved = old
        return self

    def __exit__(self, *exc: object) -> None:
        self._depth -= 1
        if self._depth:
            return
        saved = self._saved
        while saved:
            lib, old = saved.pop()
            lib.set_num_threads(old)
        if self._torch_saved is not None:
            sys.modules["torch"].set_num_threads(self._torch_saved)
            self._torch_saved = None


def _getter(lib: Any) -> Any:
    """A function returning ``lib``'s thread number: OpenBLAS' own C getter where
    ``threadpoolctl`` names it (a ctypes call, no Python layer), else the controller's
    ``get_num_threads``."""
    if getattr(lib, "internal_api", None) == "openblas":
        symbol = "omp_get_max_threads" if getattr(lib, "threading_layer", None) == "openmp" \
            else "openblas_get_num_threads"
        func = getattr(getattr(lib, "dynlib", None), symbol, None)
        if func is not None:
            return func
    return lib.get_num_threads
