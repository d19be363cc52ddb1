r"""The residual-model contract.

A residual model is the learned part :math:`g` of the dynamics

.. math:: x_{k+1} = f(x_k, u_k) + B_d\, g(x_k, u_k) + w_k,

evaluated once per SQP iteration for the whole horizon at the linearization points
:math:`z_k = [\hat x_k, \hat u_k]`, :math:`k = 0, \dots, N-1`.

Shapes (``N`` stages, ``nz = nx + nu`` inputs, ``ng`` outputs):

- ``z``: ``(N, nz)``
- ``value``: ``(N, ng)``, :math:`g(z_k)`
- ``jacobian``: ``(N, ng, nz)``, :math:`\partial g / \partial z (z_k)`, or ``None``
  meaning "use zero" (a custom Jacobian approximation, e.g. for black boxes)
- ``covariance``: ``(N, ng, ng)``, the predictive covariance :math:`\Sigma^d(z_k)`, or ``None``
- ``hessian``: ``(N, ng, nz, nz)``, :math:`\partial^2 g_i / \partial z^2 (z_k)`, only
  when asked for (``evaluate(..., hessian=True)``, implemented by
  :meth:`ResidualModel._evaluate_hessian`), else ``None``

Everything handed out is float64 numpy, C-contiguous and finite: the checks live in
:meth:`ResidualModel.evaluate` so every implementation gets them.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass

import numpy as np

from l4acados.errors import NonFiniteError, ResidualDtypeError, ResidualShapeError

__all__ = ["ResidualEvaluation", "ResidualModel", "as_batch", "check_evaluation_shapes",
           "check_model", "check_model_dimensions"]


@dataclass(frozen=True)
class ResidualEvaluation:
    """Result of one batched residual-model call (see module docstring for shapes)."""

    value: np.ndarray
    jacobian: np.ndarray | None = None
    covariance: np.ndarray | None = None
    hessian: np.ndarray | None = None

    def __init__(self, value: np.ndarray, jacobian: np.ndarray | None = None,
                 covariance: np.ndarray | None = None, hessian: np.ndarray | None = None):
        # the generated __init__ of a frozen dataclass, without its object.__setattr__ per
        # field (every model call builds one: ~0.5 µs less)
        d = self.__dict__
        d["value"], d["jacobian"], d["covariance"], d["hessian"] = (value, jacobian,
                                                                     covariance, hessian)


@dataclass(frozen=True)
class _PrecheckedEvaluation(ResidualEvaluation):
    """A result its model already guarantees to be what :meth:`ResidualModel.evaluate`
    hands out (float64, C-contiguous, finite, shapes ``(N, output_dim)`` and
    ``(N, output_dim, nz)``, no covariance): returned without a second pass over it."""


class ResidualModel(abc.ABC):
    """Abstract residual model :math:`g: \\mathbb{R}^{n_z} \\to \\mathbb{R}^{n_g}`.

    Implementations provide :meth:`_evaluate` (and may override the ``input_dim`` /
    ``output_dim`` properties, ``None`` meaning "not known in advance"). Users and
    controllers call :meth:`evaluate`, which validates input and output.
    """

    #: set by implementations that know their dimensions (``None``: not known in advance)
    _input_dim: int | None = None
    _output_dim: int | None = None

    @property
    def input_dim(self) -> int | None:
        """Expected ``nz``, or ``None`` if any width is accepted."""
        return self._input_dim

    @property
    def output_dim(self) -> int | None:
        """``ng``, or ``None`` if it is only known after the first call."""
        return self._output_dim

    @property
    def provides_covariance(self) -> bool | None:
        """Whether ``evaluate(..., covariance=True)`` gives a predictive covariance
        (``None``: not known before a call)."""
        return None

    @abc.abstractmethod
    def _evaluate(self, z: np.ndarray, *, jacobian: bool, covariance: bool) -> ResidualEvaluation:
        """Evaluate on a validated float64 batch ``z`` of shape ``(N, nz)``."""

    def _evaluate_hessian(self, z: np.ndarray, *, jacobian: bool,
                          covariance: bool) -> ResidualEvaluation:
        """Like :meth:`_evaluate`, with ``hessian (N, ng, nz, nz)`` set too. Models with
        second derivatives override it; this default raises :class:`NotImplementedError`."""
        raise NotImplementedError(f"{type(self).__name__} provides no Hessian: expected a "
                                  "model implementing _evaluate_hessian")

    def evaluate(
        self, z: np.ndarray, *, jacobian: bool = True, covariance: bool = False,
        hessian: bool = False,
    ) -> ResidualEvaluation:
        """Value (and Jacobian, covariance, Hessian) of the residual at all rows of ``z``.

        ``hessian=True`` adds ``hessian (N, ng, nz, nz)``, the second derivatives of each
        output (computed only when asked for).
        Raises :class:`ResidualShapeError`, :class:`ResidualDtypeError` or
        :class:`NonFiniteError` on bad input or output.
        """
        z = as_batch(z, self.input_dim, name="residual model input z")
        if hessian:
            out = self._evaluate_hessian(z, jacobian=jacobian, covariance=covariance)
            return validated(out, z.shape[0], z.shape[1], self.output_dim, jacobian,
                             covariance, type(self).__name__, want_hess=True)
        out = self._evaluate(z, jacobian=jacobian, covariance=covariance)
        if type(out) is _PrecheckedEvaluation and jacobian and not covariance:
            return out
        return validated(out, z.shape[0], z.shape[1], self.output_dim, jacobian, covariance,
                         type(self).__name__)

    def on_new_sampling_time(self) -> None:
        """Called by the controllers once per sampling time, before its first evaluation
        (e.g. to re-distribute inducing points along the last prediction). No-op here."""
        return None

    def value_and_jacobian(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """``(value (N, ng), jacobian (N, ng, nz) or None)``."""
        ev = self.evaluate(z, jacobian=True, covariance=False)
        return ev.value, ev.jacobian


_F64 = np.dtype(np.float64)


def as_batch(z: np.ndarray, width: int | None, *, name: str = "z") -> np.ndarray:
    """Validate and convert ``z`` to a finite float64 C-contiguous ``(N, width)`` array.

    An array that already is one is returned as it is (no copy), at the cost of a flag
    test and the finiteness check.
    """
    if (type(z) is np.ndarray and z.dtype is _F64 and z.ndim == 2 and z.flags.c_contiguous
            and z.shape[0] > 0 and (width is None or z.shape[1] == width)):
        if np.isfinite(z).all():
            return z
    arr = np.asarray(z)
    if arr.dtype.kind not in "fiu":
        raise ResidualDtypeError(f"{name}: expected a real numeric array, got dtype {arr.dtype}")
    if arr.ndim != 2 or (width is not None and arr.shape[1] != width):
        expected = f"(N, {width})" if width is not None else "(N, nz)"
        raise ResidualShapeError(f"{name}: expected shape {expected}, got {arr.shape}")
    if arr.shape[0] == 0:
        raise ResidualShapeError(f"{name}: expected at least one row, got shape {arr.shape}")
    arr = np.ascontiguousarray(arr, dtype=np.float64)
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise NonFiniteError(f"{name}: expected finite values, got {arr[tuple(bad)]} at index "
                             f"{tuple(int(i) for i in bad)}")
    return arr


def _check_array(arr, shape: tuple[int, ...], what: str, model: str) -> np.ndarray:
    if (type(arr) is np.ndarray and arr.dtype is _F64 and arr.shape == shape
            and arr.flags.c_contiguous):
        if np.isfinite(arr).all():  # already what is handed out: no copy, no second pass
            return arr
    if arr is None:
        raise ResidualShapeError(f"{model}: {what} expected shape {shape}, got None")
    a = np.asarray(arr)
    if a.dtype.kind not in "fiu":
        raise ResidualDtypeError(f"{model}: {what} expected a real floating-point array, "
                                 f"got dtype {a.dtype}")
    if a.shape != shape:
        raise ResidualShapeError(f"{model}: {what} expected shape {shape}, got {a.shape}")
    a = np.ascontiguousarray(a, dtype=np.float64)
    if not np.all(np.isfinite(a)):
        bad = np.argwhere(~np.isfinite(a))[0]
        raise NonFiniteError(f"{model}: {what} contains {a[tuple(bad)]} at index "
                             f"{tuple(int(i) for i in bad)}; expected finite values")
    return a


def validated(out: ResidualEvaluation, n: int, nz: int, ng: int | None, want_jac: bool,
              want_cov: bool, model: str, want_hess: bool = False) -> ResidualEvaluation:
    """The output check of :meth:`ResidualModel.evaluate`: ``out`` of ``n`` rows as float64
    C-contiguous finite arrays ``value (n, ng)``, ``jacobian (n, ng, nz)``, ``covariance
    (n, ng, ng)``, ``hessian (n, ng, nz, nz)`` (those asked for), converted where needed;
    :class:`ResidualShapeError`, :class:`ResidualDtypeError` or :class:`NonFiniteError`
    otherwise."""
    if not isinstance(out, ResidualEvaluation):
        raise ResidualDtypeError(f"{model}._evaluate must return a ResidualEvaluation, "
                                 f"got {type(out).__name__}")
    value = out.value
    if type(value) is not np.ndarray:
        value = np.asarray(value)
    if value.ndim != 2:
        exp = f"({n}, {ng})" if ng is not None else f"({n}, ng)"
        raise ResidualShapeError(f"{model}: value expected shape {exp}, got {value.shape}")
    ng_out = value.shape[1] if ng is None else ng
    value = _check_array(value, (n, ng_out), "value", model)
    jac = None
    if want_jac and out.jacobian is not None:
        jac = _check_array(out.jacobian, (n, ng_out, nz), "jacobian", model)
    cov = None
    if want_cov:
        cov = _check_array(out.covariance, (n, ng_out, ng_out), "covariance", model)
    hess = None
    if want_hess:
        hess = _check_array(out.hessian, (n, ng_out, nz, nz), "hessian", model)
    if value is out.value and jac is out.jacobian and cov is out.covariance \
            and hess is out.hessian:
        return out  # nothing converted: hand out the model's own result object
    return ResidualEvaluation(value, jac, cov, hess)


def _module_widths(module) -> tuple[int | None, int | None]:
    """``(in_features of the first layer, out_features of the last)`` of a torch module
    whose layers say so (``nn.Linear`` and alike), else ``None`` for the unknown one."""
    try:
        layers = [m for m in module.modules() if hasattr(m, "in_features")
                  and hasattr(m, "out_features")]
    except Exception:  # not a torch module after all
        return None, None
    if not layers:
        return None, None
    first, last = layers[0].in_features, layers[-1].out_features
    return (first if isinstance(first, int) else None,
            last if isinstance(last, int) else None)


def check_evaluation_shapes(ev: ResidualEvaluation, rows: int, ng: int, nz: int,
                            model_name: str, rows_label: str) -> None:
    """Check ``value (rows, ng)``, ``jacobian (rows, ng, nz)`` and ``covariance
    (rows, ng, ng)`` (where given); :class:`ResidualShapeError` names the first mismatch."""
    expected = {"value": (rows, ng), "jacobian": (rows, ng, nz), "covariance": (rows, ng, ng)}
    for what, shape in expected.items():
        got = getattr(ev, what)
        if got is not None and got.shape != shape:
            raise ResidualShapeError(f"{model_name}: {what} expected shape {shape} "
                                     f"({rows_label} = {rows}, ng = {ng} = B.shape[1]), "
                                     f"got {got.shape}")


def check_model(model: object) -> None:
    """``model`` is a :class:`ResidualModel` or ``None`` (``TypeError``)."""
    if model is not None and not isinstance(model, ResidualModel):
        raise TypeError(f"residual_model: expected a l4acados ResidualModel or None, got "
                        f"{type(model).__name__}")


def check_model_dimensions(model: ResidualModel | None, nz: int, ng: int) -> None:
    r"""Check, before anything is built, that ``model`` fits ``z = [x, u]`` and ``B``.

    The model is called on ``z: (N, nz)`` with ``nz = nx + nu`` (through its
    ``feature_selector`` ``S`` when it has one: the inner model then sees ``S z: (N, nf)``)
    and must return ``(N, ng)`` with ``ng = B.shape[1]``. What a model declares is
    compared: ``input_dim`` with ``nz``, ``feature_selector.nz`` with ``nz``, the first
    and last layer widths of a PyTorch module with ``nf`` (``nz`` without selector) and
    ``ng``, a ``feature_dim`` attribute (what the inner model consumes) with ``nf``, and
    ``output_dim`` with ``ng``. Widths a model does not declare are checked at the first
    call. Raises :class:`ResidualShapeError` naming the widths and ``feature_selector``.
    """
    if model is None:
        return
    name = type(model).__name__
    selector = getattr(model, "feature_selector", None)
    where = f"z = [x, u] has nz = nx + nu = {nz} entries"
    if selector is not None and getattr(selector, "nz", nz) != nz:
        raise ResidualShapeError(
            f"{name}: its feature_selector expects z of width {selector.nz}, but {where}: "
            f"build the FeatureSelector with nz={nz}")
    if model.input_dim is not None and model.input_dim != nz:
        hint = ("give it a feature_selector, e.g. FeatureSelector.from_indices([...], "
                f"nz={nz}), that picks its {model.input_dim} inputs out of z"
                if selector is None else f"build its feature_selector with nz={nz}")
        raise ResidualShapeError(f"{name} takes inputs of width {model.input_dim}, but {where}: "
                                 f"{hint}")
    nf = selector.nf if selector is not None else nz
    what = (f"its feature_selector hands it nf = {nf} features" if selector is not None
            else f"without a feature_selector it gets all of z ({nz} entries)")
    declared = getattr(model, "feature_dim", None)
    first = last = None
    module = getattr(model, "module", None)
    if module is not None and hasattr(module, "modules"):
        first, last = _module_widths(module)
    for width in (declared, first):
        if isinstance(width, int) and width != nf:
            hint = ("pass feature_selector=FeatureSelector.from_indices([...], "
                    f"nz={nz}) selecting its {width} inputs from z" if selector is None
                    else f"make the feature_selector select {width} entries of z")
            raise ResidualShapeError(f"{name}: the model expects {width} input features, but "
                                     f"{what} ({where}): {hint}")
    out = model.output_dim if model.output_dim is not None else last
    if isinstance(out, int) and out != ng:
        raise ResidualShapeError(f"{name} returns {out} outputs per stage, (N, {out}), but B "
                                 f"has ng = {ng} columns: expected the model to return (N, ng) "
                                 f"= (N, {ng}), or B of shape (nx, {out})")
