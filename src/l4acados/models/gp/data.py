r"""Data strategies: what a GP residual model does with each new measured transition.

After applying :math:`u_k` at :math:`x_k` and measuring :math:`x_{k+1}`, the residual target
of Eq. (2) is the least-squares solution of :math:`x_{k+1} - f(x_k, u_k) = B_d\, y`:

.. math:: y_k = B_d^{+}\,\big(x_{k+1} - f(x_k, u_k)\big) \in \mathbb{R}^{n_g}

(:func:`residual_targets`, Moore–Penrose pseudo-inverse). The model turns ``z_k`` into its
features and hands the pair ``(features (n, nf), targets (n, ng))`` to its data strategy:

- :class:`VoidDataStrategy` (the default, :data:`VOID_DATA_STRATEGY`): ignore it;
- :class:`RecordDataStrategy`: append it to a ``.npz`` file (``features``, ``targets``),
  written atomically every ``flush_every`` points, on :meth:`~RecordDataStrategy.flush`,
  and when the strategy is garbage collected or the interpreter exits;
- :class:`OnlineLearningStrategy`: add it to the GP's training set, and once
  ``max_points`` is reached replace a random (``selection="random"``) or the oldest
  (``selection="newest"``: keep the newest points) training point.

Strategies see the training set only through :class:`TrainingSetEditor` (``size``,
``append``, ``remove``, ``replace``), so they compose with any GP implementation; several
strategies can be given as a sequence and run in order.
"""

from __future__ import annotations

import abc
import os
import tempfile
import weakref
from pathlib import Path
from typing import Literal, Protocol, final

import numpy as np

from l4acados.errors import NonFiniteError, ShapeError

__all__ = [
    "VOID_DATA_STRATEGY",
    "DataStrategy",
    "OnlineLearningStrategy",
    "RecordDataStrategy",
    "TrainingSetEditor",
    "VoidDataStrategy",
    "load_records",
    "residual_targets",
]


def residual_targets(x_next: np.ndarray, f_xu: np.ndarray, B_d: np.ndarray) -> np.ndarray:  # noqa: N803
    """``y = B_d^+ (x_next - f_xu)``: ``(nx,) -> (ng,)`` or ``(n, nx) -> (n, ng)``.

    ``B_d``: ``(nx, ng)``. Raises :class:`~l4acados.errors.ShapeError` and
    :class:`~l4acados.errors.NonFiniteError` on bad input.
    """
    b = np.asarray(B_d, dtype=np.float64)
    xn = np.asarray(x_next, dtype=np.float64)
    fx = np.asarray(f_xu, dtype=np.float64)
    if b.ndim != 2:
        raise ShapeError(f"B_d: expected shape (nx, ng), got {b.shape}")
    nx = b.shape[0]
    if xn.shape != fx.shape or xn.ndim not in (1, 2) or xn.shape[-1] != nx:
        raise ShapeError(f"x_next and f_xu: expected equal shapes ({nx},) or (n, {nx}), got "
                         f"{xn.shape} and {fx.shape}")
    diff = xn - fx
    if not np.isfinite(diff).all():
        raise NonFiniteError(_NON_FINITE)
    return diff @ _pinv(b).T


_NON_FINITE = "residual_targets: expected finite x_next, f_xu and B_d, got NaN or Inf"
_PINV_CACHE: list[tuple[np.ndarray, np.ndarray]] = []


def _pinv(b: np.ndarray) -> np.ndarray:
    """``pinv(b)``, reused while ``b`` has the same values (an SVD per call is most of the
    cost of one target; controllers pass the same ``B_d`` at every sampling time). A new
    ``b`` is checked for finiteness (a cached one was; NaN never compares equal)."""
    if _PINV_CACHE:
        key, inv = _PINV_CACHE[0]
        if key.shape == b.shape and key.tobytes() == b.tobytes():  # (-0.0 vs 0.0: refit)
            return inv
    if not np.isfinite(b).all():
        raise NonFiniteError(_NON_FINITE)
    inv = np.linalg.pinv(b)
    _PINV_CACHE[:] = [(b.copy(), inv)]
    return inv


class TrainingSetEditor(Protocol):
    """The training set of a GP residual model, as a strategy may change it.

    Points are kept in insertion order (index 0 is the oldest); all outputs share them.
    """

    @property
    def size(self) -> int:
        """Number of training points."""

    def append(self, features: np.ndarray, targets: np.ndarray) -> None:
        """Add one point: ``features (nf,)``, ``targets (ng,)``."""

    def remove(self, index: int) -> None:
        """Remove point ``index``."""

    def replace(self, index: int, features: np.ndarray, targets: np.ndarray) -> None:
        """Remove point ``index`` and append the new point (one ``O(n^2)`` factor change)."""


class DataStrategy(abc.ABC):
    """What to do with new ``(features (n, nf), targets (n, ng))`` pairs."""

    @abc.abstractmethod
    def process(self, features: np.ndarray, targets: np.ndarray,
                training_set: TrainingSetEditor) -> None:
        """Handle the new pairs; ``training_set`` may be changed."""

    @property
    def changes_training_set(self) -> bool:
        """Whether :meth:`process` may change the training set."""
        return False


@final
class VoidDataStrategy(DataStrategy):
    """Do nothing with new data (the default: an offline-trained GP)."""

    def process(self, features, targets, training_set) -> None:
        return None

    def __repr__(self) -> str:
        return "VOID_DATA_STRATEGY"


#: The default data strategy of every GP residual model.
VOID_DATA_STRATEGY = VoidDataStrategy()


def _write_npz(path: Path, features: list[np.ndarray], targets: list[np.ndarray]) -> None:
    if not features:
        return
    f = np.concatenate(features)
    t = np.concatenate(targets)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp.npz", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, features=f, targets=t)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def load_records(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """``(features (n, nf), targets (n, ng))`` as written by :class:`RecordDataStrategy`."""
    with np.load(Path(path)) as data:
        return np.array(data["features"]), np.array(data["targets"])


@final
class RecordDataStrategy(DataStrategy):
    """Record ``(features, targets)`` pairs to the ``.npz`` file ``path``.

    The file holds all pairs recorded so far as arrays ``features (n, nf)`` and
    ``targets (n, ng)``; it is rewritten atomically (temporary file + rename in the same
    folder) every ``flush_every`` new pairs, on :meth:`flush` and at garbage collection or
    interpreter exit. With ``append=True`` an existing file's pairs are kept in front of
    the new ones. Nothing is written anywhere but ``path``.
    """

    def __init__(self, path: str | os.PathLike, *, flush_every: int = 50, append: bool = True):
        if isinstance(flush_every, bool) or not isinstance(flush_every, int) or flush_every < 1:
            raise ValueError(f"flush_every: expected a positive integer, got {flush_every!r}")
        self._path = Path(path)
        if self._path.suffix != ".npz":
            raise ValueError(f"path: expected a file name ending in .npz, got {str(path)!r}")
        self._flush_every = flush_every
        self._features: list[np.ndarray] = []
        self._targets: list[np.ndarray] = []
        if append and self._path.exists():
            f, t = load_records(self._path)
            self._features.append(f)
            self._targets.append(t)
        self._unflushed = 0
        self._finalizer = weakref.finalize(self, _write_npz, self._path, self._features,
                                           self._targets)

    @property
    def path(self) -> Path:
        """The ``.npz`` file the pairs go to."""
        return self._path

    @property
    def num_records(self) -> int:
        """Number of pairs recorded so far (written or not)."""
        return sum(f.shape[0] for f in self._features)

    def records(self) -> tuple[np.ndarray, np.ndarray]:
        """All pairs recorded so far (including those in an appended file)."""
        if not self._features:
            return np.zeros((0, 0)), np.zeros((0, 0))
        return np.concatenate(self._features), np.concatenate(self._targets)

    def process(self, features, targets, training_set) -> None:
        f = np.array(features, dtype=np.float64, ndmin=2)
        t = np.array(targets, dtype=np.float64, ndmin=2)
        if self._features and (f.shape[1:] != self._features[0].shape[1:]
                               or t.shape[1:] != self._targets[0].shape[1:]):
            raise ShapeError(f"{self._path}: expected records of widths "
                             f"({self._features[0].shape[1]}, {self._targets[0].shape[1]}), got "
                             f"({f.shape[1]}, {t.shape[1]})")
        self._features.append(f)
        self._targets.append(t)
        self._unflushed += f.shape[0]
        if self._unflushed >= self._flush_every:
            self.flush()

    def flush(self) -> None:
        """Write all pairs recorded so far to :attr:`path` now."""
        _write_npz(self._path, self._features, self._targets)
        self._unflushed = 0

    def __repr__(self) -> str:
        return f"RecordDataStrategy({str(self._path)!r})"


@final
class OnlineLearningStrategy(DataStrategy):
    """Add every new pair to the training set, at most ``max_points`` of them.

    When the set is full, the new point replaces a uniformly random old one
    (``selection="random"``, the paper's online GP) or the oldest
    (``selection="newest"``: keep the ``max_points`` newest). ``seed`` seeds the random
    choice.
    """

    def __init__(self, max_points: int, selection: Literal["random", "newest"] = "random", *,
                 seed: int | None = None):
        if isinstance(max_points, bool) or not isinstance(max_points, int | np.integer) \
                or max_points < 1:
            raise ValueError(f"max_points: expected a positive integer, got {max_points!r}")
        if selection not in ("random", "newest"):
            raise ValueError(f"selection: expected 'random' or 'newest', got {selection!r}")
        self.max_points = int(max_points)
        self.selection = selection
        self._rng = np.random.default_rng(seed)

    @property
    def changes_training_set(self) -> bool:
        return True

    def process(self, features, targets, training_set) -> None:
        f = np.array(features, dtype=np.float64, ndmin=2)
        t = np.array(targets, dtype=np.float64, ndmin=2)
        for fi, ti in zip(f, t, strict=True):
            n = training_set.size
            if n < self.max_points:
                training_set.append(fi, ti)
                continue
            while n > self.max_points:  # a set that started larger shrinks first
                training_set.remove(self._victim(n))
                n -= 1
            training_set.replace(self._victim(n), fi, ti)

    def _victim(self, n: int) -> int:
        return int(self._rng.integers(n)) if self.selection == "random" else 0

    def __repr__(self) -> str:
        return f"OnlineLearningStrategy({self.max_points}, selection={self.selection!r})"
