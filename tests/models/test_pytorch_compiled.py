"""The compiled (traced) value-and-Jacobian path of PyTorchResidualModel.

Compared with the eager path of the same model (``compile="eager"``) on the same input:
values and Jacobians agree to the rounding of the module's dtype; parameter changes are seen
at the next call; modules that cannot be traced fall back (logged) or raise, never hand out
a wrong Jacobian.
"""

from __future__ import annotations

import copy
import logging

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import l4acados.models._torch_trace as trace_module  # noqa: E402
from l4acados.errors import ResidualShapeError  # noqa: E402
from l4acados.models import PyTorchResidualModel  # noqa: E402
from l4acados.models._torch_trace import TraceError  # noqa: E402
from l4acados.models.features import FeatureSelector  # noqa: E402


def _z(nz: int, n: int = 7, seed: int = 3) -> np.ndarray:
    return 0.8 * np.random.default_rng(seed).standard_normal((n, nz))


def _tol(dtype):
    return dict(rtol=1e-13, atol=1e-13) if dtype == torch.float64 else dict(rtol=2e-6,
                                                                              atol=2e-6)


class Gated(torch.nn.Module):
    """Convolution-free custom module: a gated residual block with a buffer and an
    elementwise product of two branches, ``(N, nf) -> (N, ng)``."""

    def __init__(self, nf: int, ng: int, hidden: int = 16):
        super().__init__()
        self.a = torch.nn.Linear(nf, hidden)
        self.b = torch.nn.Linear(nf, hidden)
        self.out = torch.nn.Linear(hidden, ng)
        self.register_buffer("shift", torch.linspace(-1.0, 1.0, ng))

    def forward(self, x):
        h = torch.tanh(self.a(x)) * torch.sigmoid(self.b(x)) + torch.sin(x).sum(-1, keepdim=True)
        return self.out(h) ** 2 + self.shift + x[:, :1] * x[:, -1:]


def _pair(module, **kw):
    compiled = PyTorchResidualModel(module, compile="trace", **kw)
    eager = PyTorchResidualModel(copy.deepcopy(module), compile="eager", **kw)
    return compiled, eager


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["float32", "float64"])
@pytest.mark.parametrize("case", ["mlp", "mlp-indices", "mlp-matrix", "gated", "gated-fwd",
                                  "wide-output"])
def test_compiled_equals_eager(case, dtype, torch_mlp):
    sel = None
    if case == "mlp":
        module, nz = torch_mlp(3, 2, layers=2), 3
    elif case == "mlp-indices":
        module, nz = torch_mlp(2, 2), 4
        sel = FeatureSelector([3, 1], nz=4)
    elif case == "mlp-matrix":
        module, nz = torch_mlp(2, 1), 3
        sel = FeatureSelector(np.array([[1.0, 0.5, 0.0], [0.0, -2.0, 1.0]]))
    elif case in ("gated", "gated-fwd"):
        module, nz = Gated(3, 2), 3
    else:  # ng > nf: auto picks forward mode
        module, nz = torch_mlp(2, 5), 2
    module = module.to(dtype)
    kw = {"feature_selector": sel} if sel is not None else {"input_dim": nz}
    if case == "gated-fwd":
        kw["jacobian"] = "fwd"
    compiled, eager = _pair(module, **kw)
    for n in (1, 7, 30):  # one graph per batch size
        z = _z(nz, n)
        a, b = compiled.evaluate(z), eager.evaluate(z)
        np.testing.assert_allclose(a.value, b.value, **_tol(dtype))
        np.testing.assert_allclose(a.jacobian, b.jacobian, **_tol(dtype))
        assert a.value.flags.c_contiguous and a.jacobian.flags.c_contiguous
        assert a.value.dtype == np.float64 and a.jacobian.shape == (n, b.value.shape[1], nz)
    assert compiled.compiled and compiled.compile_fallback_reason is None
    assert not eager.compiled


def test_compiled_jacobian_matches_finite_differences(torch_mlp):
    model = PyTorchResidualModel(Gated(3, 2).double(), input_dim=3)
    z = _z(3, 4)
    ev = model.evaluate(z)
    assert model.compiled
    h = 1e-6
    for j in range(3):
        dz = np.zeros_like(z)
        dz[:, j] = h
        fd = (model.evaluate(z + dz, jacobian=False).value
              - model.evaluate(z - dz, jacobian=False).value) / (2 * h)
        np.testing.assert_allclose(ev.jacobian[:, :, j], fd, rtol=1e-7, atol=1e-8)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["shared", "converted"])
def test_parameter_changes_are_seen_at_the_next_call(dtype, torch_mlp, monkeypatch):
    mlp = torch_mlp(3, 2)  # float64 module: float32 model holds converted copies
    model = PyTorchResidualModel(mlp, dtype=dtype)
    traces = []
    real = trace_module.trace_value_and_jacobian

    def spy(*a, **k):
        traces.append(1)
        return real(*a, **k)

    monkeypatch.setattr("l4acados.models.pytorch.trace_value_and_jacobian", spy)
    z = _z(3)
    model.evaluate(z)
    assert model.compiled and len(traces) == 1

    def expect_current():
        ref = PyTorchResidualModel(copy.deepcopy(mlp), dtype=dtype, compile="eager").evaluate(z)
        got = model.evaluate(z)
        np.testing.assert_allclose(got.value, ref.value, **_tol(dtype))
        np.testing.assert_allclose(got.jacobian, ref.jacobian, **_tol(dtype))
        return got

    before = model.evaluate(z)
    opt = torch.optim.SGD(mlp.parameters(), lr=0.1)  # an optimizer step, in place
    loss = (mlp(torch.from_numpy(z)) ** 2).sum()
    loss.backward()
    opt.step()
    after = expect_current()
    assert not np.allclose(after.jacobian, before.jacobian)
    mlp.load_state_dict({k: v * 0.5 for k, v in mlp.state_dict().items()})  # in place too
    expect_current()
    with torch.no_grad():
        mlp[0].weight.data = torch.ones_like(mlp[0].weight)  # new storage, same shape
    expect_current()
    assert len(traces) == 1  # parameters are graph inputs: no rebuild needed so far
    mlp[0].weight = torch.nn.Parameter(2 * torch.ones_like(mlp[0].weight))  # new object
    model.sync_parameters()  # documented: replacing a parameter object needs a sync
    assert not model.compiled
    expect_current()
    assert model.compiled and len(traces) == 2


def test_data_dependent_control_flow_falls_back_with_logged_reason(caplog):
    class Branchy(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.lin = torch.nn.Linear(2, 2).double()

        def forward(self, x):
            y = self.lin(x)
            if y.sum() > 0:  # Python control flow on data: a trace would freeze one branch
                return torch.tanh(y)
            return y**3

    module = Branchy()
    z = _z(2)
    with caplog.at_level(logging.WARNING, logger="l4acados.models.pytorch"):
        model = PyTorchResidualModel(module, input_dim=2)
        for zz in (z, -z, 3 * z):
            ev = model.evaluate(zz)
            ref = PyTorchResidualModel(module, input_dim=2, compile="eager").evaluate(zz)
            np.testing.assert_array_equal(ev.jacobian, ref.jacobian)
    assert not model.compiled and "tracing Branchy failed" in model.compile_fallback_reason
    assert any("eager path" in r.getMessage() for r in caplog.records)
    with pytest.raises(TraceError, match="tracing Branchy failed"):
        PyTorchResidualModel(module, input_dim=2, compile="trace").evaluate(z)


def test_item_call_falls_back():
    class Scalar(torch.nn.Module):
        def forward(self, x):
            return x * float(x.abs().max().item())

    model = PyTorchResidualModel(Scalar(), input_dim=2, dtype=torch.float64)
    z = _z(2)
    ev = model.evaluate(z)
    assert not model.compiled and model.compile_fallback_reason
    ref = PyTorchResidualModel(Scalar(), input_dim=2, dtype=torch.float64,
                               compile="eager").evaluate(z)
    np.testing.assert_array_equal(ev.jacobian, ref.jacobian)


def test_random_module_disagrees_with_its_trace_and_falls_back():
    net = torch.nn.Sequential(torch.nn.Linear(2, 64), torch.nn.Dropout(0.5),
                              torch.nn.Linear(64, 1)).double()
    net.train()  # dropout active: every call differs
    model = PyTorchResidualModel(net, input_dim=2, jacobian="batched")
    model.evaluate(_z(2))
    assert not model.compiled and "disagrees with the eager path" in model.compile_fallback_reason


def test_output_shape_changing_between_calls_is_an_error_not_a_wrong_jacobian():
    class Growing(torch.nn.Module):
        """Output width grows with every call (stateful)."""

        def __init__(self):
            super().__init__()
            self.calls = 0

        def forward(self, x):
            self.calls += 1
            return x[:, :1].repeat(1, self.calls)

    model = PyTorchResidualModel(Growing(), input_dim=2, dtype=torch.float64, jacobian="batched")
    with pytest.raises((ResidualShapeError, TraceError)):
        for n in (3, 4, 5):
            model.evaluate(_z(2, n))

    class BatchIgnoring(torch.nn.Module):
        def forward(self, x):
            return x[:1] * 2.0  # (1, nf) whatever N is

    for compile_mode in ("auto", "trace"):
        m = PyTorchResidualModel(BatchIgnoring(), input_dim=2, dtype=torch.float64,
                                 compile=compile_mode)
        with pytest.raises((ResidualShapeError, TraceError), match="expected"):
            m.evaluate(_z(2, 4))


def test_compile_option_is_checked(torch_mlp):
    with pytest.raises(ValueError, match="compile must be"):
        PyTorchResidualModel(torch_mlp(3, 2), compile="jit")


def test_value_only_calls_and_nonfinite_input_on_the_compiled_model(torch_mlp):
    from l4acados.errors import NonFiniteError

    mlp = torch_mlp(3, 2)
    model = PyTorchResidualModel(mlp)
    z = _z(3)
    full = model.evaluate(z)
    assert model.compiled
    np.testing.assert_allclose(model.evaluate(z, jacobian=False).value, full.value,
                               rtol=1e-14, atol=1e-14)
    bad = z.copy()
    bad[2, 1] = np.nan
    with pytest.raises(NonFiniteError, match=r"\(2, 1\)"):
        model.evaluate(bad)


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["float32", "float64"])
def test_compiled_on_cuda_matches_eager_cpu(dtype, torch_mlp):
    mlp = torch_mlp(2, 2, layers=2).to(dtype)
    sel = FeatureSelector([0, 2], nz=3)
    gpu = PyTorchResidualModel(mlp, feature_selector=sel, device="cuda", compile="trace")
    cpu = PyTorchResidualModel(mlp, feature_selector=sel, compile="eager")
    z = _z(3, 20)
    a, b = gpu.evaluate(z), cpu.evaluate(z)
    assert gpu.compiled
    tol = dict(rtol=1e-5, atol=1e-5) if dtype == torch.float32 else dict(rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(a.value, b.value, **tol)
    np.testing.assert_allclose(a.jacobian, b.jacobian, **tol)
    with torch.no_grad():
        mlp[0].bias.add_(0.5)  # CPU module, CUDA copies: refreshed at the next call
    np.testing.assert_allclose(gpu.evaluate(z).value, cpu.evaluate(z).value, **tol)
