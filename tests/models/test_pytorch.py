"""PyTorchResidualModel beyond the contract: modes, dtypes, devices, parameter handling."""

from __future__ import annotations

import copy

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import l4acados.models.pytorch as pytorch_module  # noqa: E402
from l4acados.errors import ResidualShapeError  # noqa: E402
from l4acados.models import PyTorchFeatureSelector, PyTorchResidualModel  # noqa: E402
from l4acados.models.features import FeatureSelector  # noqa: E402


def _z(nz: int, n: int = 5) -> np.ndarray:
    return 0.8 * np.random.default_rng(7).standard_normal((n, nz))


def test_lazy_names_and_selector_alias():
    import l4acados.models as models

    assert models.PyTorchResidualModel is PyTorchResidualModel
    assert PyTorchFeatureSelector is FeatureSelector


def test_value_matches_module(torch_mlp):
    mlp = torch_mlp(3, 2)
    z = _z(3)
    ev = PyTorchResidualModel(mlp).evaluate(z)
    with torch.no_grad():
        expected = mlp(torch.from_numpy(z)).numpy()
    np.testing.assert_allclose(ev.value, expected, rtol=1e-14, atol=1e-14)


@pytest.mark.parametrize(("nf", "ng", "expected"), [(3, 2, "batched"), (3, 3, "batched"),
                                                    (2, 4, "jacfwd")])
def test_auto_mode_choice_and_modes_agree(monkeypatch, nf, ng, expected, torch_mlp):
    used = []

    def spy(name):
        real = getattr(pytorch_module, name)
        return lambda *a, **k: used.append(name) or real(*a, **k)

    monkeypatch.setattr(pytorch_module, "jacrev", spy("jacrev"))
    monkeypatch.setattr(pytorch_module, "jacfwd", spy("jacfwd"))
    real_batched = PyTorchResidualModel._batched_jacobian
    monkeypatch.setattr(PyTorchResidualModel, "_batched_jacobian",
                        lambda self, f: used.append("batched") or real_batched(self, f))
    mlp = torch_mlp(nf, ng)
    z = _z(nf)
    auto = PyTorchResidualModel(mlp).evaluate(z)
    assert used == [expected]
    assert PyTorchResidualModel(mlp).output_dim is None
    for mode in ("batched", "rev", "fwd"):
        other = PyTorchResidualModel(mlp, jacobian=mode).evaluate(z)
        np.testing.assert_allclose(other.value, auto.value, rtol=1e-13, atol=1e-14)
        np.testing.assert_allclose(other.jacobian, auto.jacobian, rtol=1e-12, atol=1e-13)


def test_float32_module_gives_float64_close_to_float64_module(torch_mlp):
    mlp64 = torch_mlp(3, 2, hidden=16)
    mlp32 = copy.deepcopy(mlp64).float()
    z = _z(3)
    ref = PyTorchResidualModel(mlp64).evaluate(z)
    model32 = PyTorchResidualModel(mlp32)
    assert model32.dtype == torch.float32
    ev32 = model32.evaluate(z)
    assert ev32.value.dtype == np.float64 and ev32.jacobian.dtype == np.float64
    np.testing.assert_allclose(ev32.value, ref.value, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(ev32.jacobian, ref.jacobian, rtol=1e-4, atol=1e-5)
    assert not np.array_equal(ev32.value, ref.value)  # it really ran in float32
    # asking for float64 evaluates a float64 copy of the parameters; the module stays float32
    up = PyTorchResidualModel(mlp32, dtype=torch.float64)
    ev_up = up.evaluate(z)
    assert next(mlp32.parameters()).dtype == torch.float32
    ref_up = PyTorchResidualModel(mlp32.double()).evaluate(z)
    np.testing.assert_allclose(ev_up.value, ref_up.value, rtol=1e-14, atol=1e-14)


def test_parameters_untouched_and_no_graph_over_them(torch_mlp):
    mlp = torch_mlp(3, 2)
    versions = [p._version for p in mlp.parameters()]
    model = PyTorchResidualModel(mlp)
    with torch.enable_grad():
        model.evaluate(_z(3))
        model.evaluate(_z(3), jacobian=False)
    for p, v in zip(mlp.parameters(), versions, strict=True):
        assert p.requires_grad and p.grad is None and p._version == v
    assert all(not t.requires_grad for t in model._params.values())


def test_inplace_parameter_updates_are_seen_also_by_converted_copies(torch_mlp):
    mlp = torch_mlp(3, 2)
    model = PyTorchResidualModel(mlp)
    converted = PyTorchResidualModel(mlp, dtype=torch.float32)
    z = _z(3)
    before, before32 = model.evaluate(z).value, converted.evaluate(z).value
    with torch.no_grad():
        mlp[-1].bias.add_(1.0)  # like an optimizer step
    np.testing.assert_allclose(model.evaluate(z).value, before + 1.0, rtol=1e-12)
    # the float32 copy is refreshed because the parameter's version counter moved
    np.testing.assert_allclose(converted.evaluate(z).value, before32 + 1.0, rtol=1e-6)
    np.testing.assert_allclose(converted.evaluate(z, jacobian=False).value, before32 + 1.0,
                               rtol=1e-6)


def test_buffers_are_used():
    class Scaled(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.lin = torch.nn.Linear(2, 2).double()
            self.register_buffer("scale", torch.tensor([2.0, -3.0], dtype=torch.float64))

        def forward(self, x):
            return self.lin(x) * self.scale

    module = Scaled()
    z = _z(2)
    ev = PyTorchResidualModel(module, input_dim=2).evaluate(z)
    w = module.lin.weight.detach().numpy()
    np.testing.assert_allclose(ev.jacobian, np.broadcast_to(w * [[2.0], [-3.0]], (5, 2, 2)),
                               rtol=1e-14)


def test_parameter_free_module_uses_default_dtype():
    model = PyTorchResidualModel(torch.nn.Tanh(), input_dim=2)
    assert model.dtype == torch.get_default_dtype() and model.device.type == "cpu"
    z = _z(2)
    ev = model.evaluate(z)
    np.testing.assert_allclose(ev.value, np.tanh(z), rtol=1e-6)
    np.testing.assert_allclose(ev.jacobian[:, [0, 1], [0, 1]], 1 - np.tanh(z) ** 2, rtol=1e-5)
    assert np.all(ev.jacobian[:, [0, 1], [1, 0]] == 0)


def test_feature_selection_chain_rule(torch_mlp):
    mlp = torch_mlp(2, 3)
    z = _z(4)
    plain = PyTorchResidualModel(mlp)
    mask = PyTorchResidualModel(mlp, feature_selector=FeatureSelector([0, 1, 0, 1]))
    ev_plain, ev_mask = plain.evaluate(z[:, [1, 3]]), mask.evaluate(z)
    np.testing.assert_allclose(ev_mask.value, ev_plain.value, rtol=1e-14)
    np.testing.assert_array_equal(ev_mask.jacobian[:, :, [0, 2]], 0.0)
    np.testing.assert_allclose(ev_mask.jacobian[:, :, [1, 3]], ev_plain.jacobian, rtol=1e-14)
    s = np.array([[1.0, 0.0, 2.0, 0.0], [0.0, -1.0, 0.0, 0.5]])
    lin = PyTorchResidualModel(mlp, feature_selector=FeatureSelector(s)).evaluate(z)
    ev_f = plain.evaluate(z @ s.T)
    np.testing.assert_allclose(lin.value, ev_f.value, rtol=1e-14)
    np.testing.assert_allclose(lin.jacobian, ev_f.jacobian @ s, rtol=1e-13)


def test_bad_arguments(torch_mlp):
    mlp = torch_mlp(3, 2)
    with pytest.raises(TypeError, match="torch.nn.Module"):
        PyTorchResidualModel(lambda x: x)
    with pytest.raises(ValueError, match="'auto', 'batched', 'rev' or 'fwd'"):
        PyTorchResidualModel(mlp, jacobian="central")
    with pytest.raises(TypeError, match="floating-point"):
        PyTorchResidualModel(mlp, dtype=torch.int64)
    with pytest.raises(TypeError, match="FeatureSelector"):
        PyTorchResidualModel(mlp, feature_selector=[0, 1])
    with pytest.raises(ValueError, match="contradicts"):
        PyTorchResidualModel(mlp, feature_selector=FeatureSelector([0, 1], nz=4), input_dim=3)
    with pytest.raises(TypeError, match="no predictive covariance"):
        PyTorchResidualModel(mlp).evaluate(_z(3), covariance=True)


@pytest.mark.parametrize("jacobian", [False, True])
def test_module_with_wrong_output_shape(jacobian):
    class Flat(torch.nn.Module):
        def forward(self, x):
            return x.sum(dim=1)  # (N,) instead of (N, ng)

    with pytest.raises(ResidualShapeError, match=r"expected output shape \("):
        PyTorchResidualModel(Flat(), input_dim=3).evaluate(_z(3), jacobian=jacobian)


def test_output_dim_fixed_after_first_call(torch_mlp):
    model = PyTorchResidualModel(torch_mlp(3, 2))
    model.evaluate(_z(3), jacobian=False)
    assert model.output_dim == 2


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_cuda_matches_cpu(dtype, torch_mlp):
    mlp = torch_mlp(3, 2, dtype=getattr(torch, dtype))
    z = _z(3)
    cpu = PyTorchResidualModel(mlp, feature_selector=FeatureSelector([0, 2, 1, 2], nz=3))
    gpu = PyTorchResidualModel(mlp, feature_selector=cpu.feature_selector, device="cuda")
    assert next(mlp.parameters()).device.type == "cpu"  # the module is not moved
    assert gpu.device.type == "cuda"
    a, b = cpu.evaluate(z), gpu.evaluate(z)
    tol = 1e-5 if dtype == "float32" else 1e-12
    np.testing.assert_allclose(b.value, a.value, rtol=tol, atol=tol)
    np.testing.assert_allclose(b.jacobian, a.jacobian, rtol=tol, atol=tol)
    gpu_module = PyTorchResidualModel(copy.deepcopy(mlp).cuda())
    assert gpu_module.device.type == "cuda"
    np.testing.assert_allclose(gpu_module.evaluate(z).value, a.value, rtol=tol, atol=tol)


class _ThreadProbe(torch.nn.Module):
    """A linear map that records torch's intra-op thread count each time it runs."""

    def __init__(self):
        super().__init__()
        self.lin = torch.nn.Linear(3, 2).double()
        self.seen: list[int] = []

    def forward(self, x):
        self.seen.append(torch.get_num_threads())
        return self.lin(x)


@pytest.mark.parametrize("hessian", [False, True])
def test_threads_apply_inside_each_call_and_are_restored(hessian):
    """``threads=1``: the module runs with one torch thread (value, Jacobian, Hessian), the
    process' setting is back afterwards; ``threads=None`` leaves it alone; bad values are
    refused at construction."""
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        probe = _ThreadProbe()
        model = PyTorchResidualModel(probe, compile="eager", threads=1)
        assert model.threads == 1
        z = np.random.default_rng(0).normal(size=(4, 3))
        ev = model.evaluate(z, jacobian=True, hessian=hessian)
        assert probe.seen and set(probe.seen) == {1}
        assert torch.get_num_threads() == 2
        np.testing.assert_allclose(ev.jacobian[0], probe.lin.weight.detach().numpy())
        probe.seen.clear()
        PyTorchResidualModel(probe, compile="eager").evaluate(z, jacobian=True)
        assert set(probe.seen) == {2}
    finally:
        torch.set_num_threads(before)
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="threads"):
            PyTorchResidualModel(_ThreadProbe(), threads=bad)
