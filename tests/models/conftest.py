"""Shared fixtures and the model lists that drive the contract tests.

``CONTRACT_MODEL_FACTORIES`` is a list of ``(id, factory)``; ``factory()`` returns
``(model, nz, ng, supports_covariance)`` for a float64 model with ``model.input_dim == nz``
and a Jacobian (never ``None``). ``NONFINITE_MODEL_FACTORIES`` is a list of
``(id, factory)`` with ``factory()`` returning ``(model, nz)`` for a model whose output is
NaN or Inf at every input. Factories run inside the tests (module-scoped), so a factory
that needs an optional framework calls ``pytest.importorskip`` and the case is skipped.

To add models from another file without editing this one, create
``tests/models/_gp_factories.py`` defining ``GP_FACTORIES`` (same format as
``CONTRACT_MODEL_FACTORIES``) and, optionally, ``GP_NONFINITE_FACTORIES``. It is loaded by
path (no package needed) when it exists, and its entries are appended.
"""

from __future__ import annotations

import importlib.util
from collections.abc import Callable
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

from l4acados.models import CallableResidualModel, FiniteDifferenceResidualModel
from l4acados.models.base import ResidualModel
from l4acados.models.features import FeatureSelector

ContractFactory = Callable[[], tuple[ResidualModel, int, int, bool]]
NonFiniteFactory = Callable[[], tuple[ResidualModel, int]]

# --- small models ---------------------------------------------------------------------------


def _g(z: np.ndarray) -> np.ndarray:
    """Smooth test residual ``(N, 3) -> (N, 2)``."""
    return np.stack([np.sin(z[:, 0]) * z[:, 1], z[:, 2] ** 2 + np.cos(z[:, 0])], axis=1)


def _g_jac(z: np.ndarray) -> np.ndarray:
    jac = np.zeros((z.shape[0], 2, 3))
    jac[:, 0, 0] = np.cos(z[:, 0]) * z[:, 1]
    jac[:, 0, 1] = np.sin(z[:, 0])
    jac[:, 1, 0] = -np.sin(z[:, 0])
    jac[:, 1, 2] = 2 * z[:, 2]
    return jac


def _g_cov(z: np.ndarray) -> np.ndarray:
    d = np.exp(-(z**2).sum(axis=1))  # (N,)
    base = np.array([[2.0, 0.5], [0.5, 1.0]])
    return 0.1 * base[None] * (1.0 + d)[:, None, None]


def make_torch_mlp(nf: int, ng: int, *, hidden: int = 8, layers: int = 1, dtype=None,
                   seed: int = 0):
    """Tanh MLP ``(N, nf) -> (N, ng)`` with weights from a numpy RNG (no global torch RNG)."""
    torch = pytest.importorskip("torch")
    dtype = torch.float64 if dtype is None else dtype
    sizes = [nf] + [hidden] * layers + [ng]
    mods: list = []
    for i in range(len(sizes) - 1):
        mods += [torch.nn.Linear(sizes[i], sizes[i + 1]), torch.nn.Tanh()]
    mlp = torch.nn.Sequential(*mods[:-1]).to(dtype)
    rng = np.random.default_rng(seed)
    with torch.no_grad():
        for p in mlp.parameters():
            p.copy_(torch.from_numpy(0.7 * rng.standard_normal(tuple(p.shape))))
    return mlp


def make_jax_mlp(nf: int, ng: int, *, hidden: int = 8, seed: int = 0, dtype=np.float64):
    """One-hidden-layer tanh MLP as a JAX function of one feature vector ``(nf,) -> (ng,)``."""
    pytest.importorskip("jax")
    import jax.numpy as jnp

    rng = np.random.default_rng(seed)
    w1, b1 = rng.standard_normal((hidden, nf)), rng.standard_normal(hidden)
    w2, b2 = rng.standard_normal((ng, hidden)), rng.standard_normal(ng)
    w1, b1, w2, b2 = (a.astype(dtype) for a in (w1, b1, w2, b2))

    def fun(f):
        f = f.astype(dtype)
        return w2 @ jnp.tanh(w1 @ f + b1) + b2 + jnp.sin(f[0])

    return fun


# --- contract model list ----------------------------------------------------------------------


def _callable_analytic():
    return CallableResidualModel(_g, _g_jac, covariance=_g_cov, input_dim=3,
                                 output_dim=2), 3, 2, True


def _finite_difference():
    model = FiniteDifferenceResidualModel(_g, input_dim=3, output_dim=2)
    # the contract compares Jacobians with finite differences: for this model the
    # reference must be independent of them (test_contract reads this attribute)
    model.analytic_jacobian = _g_jac
    return model, 3, 2, False


def _torch(nf, ng, selector=None, jacobian="auto", input_dim=None):
    def factory():
        from l4acados.models.pytorch import PyTorchResidualModel

        model = PyTorchResidualModel(make_torch_mlp(nf, ng), feature_selector=selector,
                                     jacobian=jacobian, input_dim=input_dim)
        return model, selector.nz if selector is not None else input_dim, ng, False

    return factory


def _jax(nf, ng, selector=None, jacobian="auto", input_dim=None):
    def factory():
        from l4acados.models.jax import JAXResidualModel

        model = JAXResidualModel(make_jax_mlp(nf, ng), feature_selector=selector,
                                 jacobian=jacobian, input_dim=input_dim)
        return model, selector.nz if selector is not None else input_dim, ng, False

    return factory


_MATRIX = np.array([[1.0, 0.5, 0.0, -1.0], [0.0, 2.0, 1.0, 0.0]])  # (nf=2, nz=4)

CONTRACT_MODEL_FACTORIES: list[tuple[str, ContractFactory]] = [
    ("callable-analytic", _callable_analytic),
    ("finite-difference", _finite_difference),
    ("torch-auto", _torch(3, 2, input_dim=3)),
    ("torch-auto-wide-output", _torch(2, 4, input_dim=2)),
    ("torch-fwd-mask", _torch(2, 2, FeatureSelector([True, False, True]), "fwd")),
    ("torch-rev-indices", _torch(3, 2, FeatureSelector([3, 0, 3], nz=5), "rev")),
    ("torch-rev-matrix", _torch(2, 3, FeatureSelector(_MATRIX), "rev")),
    ("torch-batched-indices", _torch(3, 2, FeatureSelector([4, 1, 1], nz=5), "batched")),
    ("jax-auto", _jax(3, 2, input_dim=3)),
    ("jax-rev-indices", _jax(2, 3, FeatureSelector([2, 0], nz=4), "rev")),
    ("jax-fwd-matrix", _jax(2, 2, FeatureSelector(_MATRIX), "fwd")),
]


def _nan_callable():
    return CallableResidualModel(lambda z: np.full((z.shape[0], 2), np.nan), input_dim=3), 3


def _nan_torch():
    torch = pytest.importorskip("torch")
    from l4acados.models.pytorch import PyTorchResidualModel

    class NaNHead(torch.nn.Module):
        def forward(self, x):
            return torch.log(-(x**2) - 1.0)  # NaN everywhere, with a NaN derivative too

    return PyTorchResidualModel(torch.nn.Sequential(make_torch_mlp(3, 2), NaNHead()),
                                input_dim=3), 3


def _nan_jax():
    pytest.importorskip("jax")
    import jax.numpy as jnp

    from l4acados.models.jax import JAXResidualModel

    return JAXResidualModel(lambda f: jnp.sqrt(-(f[:2] ** 2) - 1.0), input_dim=3), 3


NONFINITE_MODEL_FACTORIES: list[tuple[str, NonFiniteFactory]] = [
    ("callable-nan", _nan_callable),
    ("torch-nan", _nan_torch),
    ("jax-nan", _nan_jax),
]


def _load_optional(name: str) -> ModuleType | None:
    path = Path(__file__).with_name(f"{name}.py")
    if not path.exists():
        return None
    spec = importlib.util.spec_from_file_location(f"l4acados_tests_models_{name}", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


_gp = _load_optional("_gp_factories")
if _gp is not None:
    CONTRACT_MODEL_FACTORIES += list(_gp.GP_FACTORIES)
    NONFINITE_MODEL_FACTORIES += list(getattr(_gp, "GP_NONFINITE_FACTORIES", []))


def pytest_configure(config: pytest.Config) -> None:
    # torch's forward-mode AD loads its decompositions with torch.jit.script on first use
    # (torch 2.13): a deprecation inside torch, not in l4acados.
    config.addinivalue_line(
        "filterwarnings", r"ignore:`torch\.jit\.script` is deprecated:DeprecationWarning")


# --- parametrization --------------------------------------------------------------------------


def pytest_generate_tests(metafunc: pytest.Metafunc) -> None:
    """Parametrize ``contract_case`` / ``nonfinite_case`` over the lists above."""
    for name, entries in (("contract_case", CONTRACT_MODEL_FACTORIES),
                          ("nonfinite_case", NONFINITE_MODEL_FACTORIES)):
        if name in metafunc.fixturenames:
            metafunc.parametrize(name, [f for _, f in entries], ids=[i for i, _ in entries],
                                 indirect=True, scope="module")


@pytest.fixture(scope="module")
def contract_case(request: pytest.FixtureRequest) -> tuple[ResidualModel, int, int, bool]:
    """``(model, nz, ng, supports_covariance)`` from one contract factory."""
    return request.param()


@pytest.fixture(scope="module")
def nonfinite_case(request: pytest.FixtureRequest) -> tuple[ResidualModel, int]:
    """``(model, nz)`` for a model whose output is non-finite."""
    return request.param()


@pytest.fixture
def torch_mlp() -> Callable[..., object]:
    """:func:`make_torch_mlp`, for test modules (they do not import conftest)."""
    return make_torch_mlp


@pytest.fixture
def jax_mlp() -> Callable[..., object]:
    """:func:`make_jax_mlp`, for test modules."""
    return make_jax_mlp


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)
