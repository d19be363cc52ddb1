"""JAXResidualModel beyond the contract: modes, float32 functions, tracing, lazy import."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

jax = pytest.importorskip("jax")
jnp = pytest.importorskip("jax.numpy")

from l4acados.errors import ResidualShapeError  # noqa: E402
from l4acados.models import JAXResidualModel  # noqa: E402
from l4acados.models.features import FeatureSelector  # noqa: E402


def _z(nz: int, n: int = 5) -> np.ndarray:
    return 0.8 * np.random.default_rng(3).standard_normal((n, nz))


def test_package_import_loads_neither_jax_nor_torch():
    code = ("import sys, l4acados, l4acados.models; "
            "print(sorted(m for m in ('jax', 'torch', 'gpytorch') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, timeout=60)
    assert out.stdout.strip() == "[]"


def test_value_and_jacobian_analytic():
    w = np.array([[1.0, -2.0, 0.5], [0.3, 0.0, 1.0]])  # (ng, nf)
    model = JAXResidualModel(lambda f: jnp.tanh(w @ f), input_dim=3)
    assert jax.config.jax_enable_x64
    z = _z(3)
    ev = model.evaluate(z)
    t = np.tanh(z @ w.T)
    np.testing.assert_allclose(ev.value, t, rtol=1e-14)
    np.testing.assert_allclose(ev.jacobian, (1 - t**2)[:, :, None] * w[None], rtol=1e-13,
                               atol=1e-15)
    assert model.output_dim == 2


@pytest.mark.parametrize(("nf", "ng"), [(3, 2), (2, 4)])
def test_modes_agree(jax_mlp, nf, ng):
    fun = jax_mlp(nf, ng)
    z = _z(nf)
    ref = JAXResidualModel(fun, jacobian="auto").evaluate(z)
    for mode in ("rev", "fwd"):
        ev = JAXResidualModel(fun, jacobian=mode).evaluate(z)
        np.testing.assert_allclose(ev.value, ref.value, rtol=1e-13, atol=1e-14)
        np.testing.assert_allclose(ev.jacobian, ref.jacobian, rtol=1e-12, atol=1e-13)


def test_float32_function_gives_float64_close_to_float64(jax_mlp):
    z = _z(3)
    ref = JAXResidualModel(jax_mlp(3, 2)).evaluate(z)
    ev = JAXResidualModel(jax_mlp(3, 2, dtype=np.float32)).evaluate(z)
    assert ev.value.dtype == np.float64 and ev.jacobian.dtype == np.float64
    np.testing.assert_allclose(ev.value, ref.value, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(ev.jacobian, ref.jacobian, rtol=1e-4, atol=1e-5)
    assert not np.array_equal(ev.value, ref.value)  # it really ran in float32


def test_traced_once_per_batch_shape():
    traces = []

    def fun(f):
        traces.append(f.shape)
        return jnp.sin(f[:2]) * f[2]

    model = JAXResidualModel(fun, input_dim=3)
    z = _z(3)
    model.evaluate(z)
    n_first = len(traces)
    for _ in range(3):
        model.evaluate(z + 0.1)
    assert len(traces) == n_first


def test_feature_selection_chain_rule(jax_mlp):
    fun = jax_mlp(2, 3)
    z = _z(4)
    plain = JAXResidualModel(fun).evaluate(z[:, [3, 1]])
    sel = JAXResidualModel(fun, feature_selector=FeatureSelector([3, 1], nz=4)).evaluate(z)
    np.testing.assert_allclose(sel.value, plain.value, rtol=1e-14)
    np.testing.assert_array_equal(sel.jacobian[:, :, [0, 2]], 0.0)
    np.testing.assert_allclose(sel.jacobian[:, :, [3, 1]], plain.jacobian, rtol=1e-14)


def test_batch_function_is_refused():
    # written for a batch (N, nf) -> (N, ng): on one row it returns a 2-D array
    model = JAXResidualModel(lambda f: jnp.atleast_2d(f) @ jnp.ones((3, 2)), input_dim=3)
    with pytest.raises(ResidualShapeError, match=r"one feature vector \(3,\) to \(ng,\)"):
        model.evaluate(_z(3))


def test_bad_arguments():
    with pytest.raises(TypeError, match="callable"):
        JAXResidualModel(3.0)
    with pytest.raises(ValueError, match="'auto', 'rev' or 'fwd'"):
        JAXResidualModel(jnp.sin, jacobian="central")
    with pytest.raises(ValueError, match="contradicts"):
        JAXResidualModel(jnp.sin, feature_selector=FeatureSelector([0], nz=2), input_dim=3)
    with pytest.raises(TypeError, match="no predictive covariance"):
        JAXResidualModel(jnp.sin, input_dim=3).evaluate(_z(3), covariance=True)
    with pytest.raises(ResidualShapeError, match=r"value expected shape \(5, 4\)"):
        JAXResidualModel(jnp.sin, input_dim=3, output_dim=4).evaluate(_z(3))
