"""The quick call of ``GPyTorchResidualModel.evaluate`` (``_QuickCall``): a float64,
C-contiguous ``z`` of a shape seen before goes straight to the compiled whole prediction.

It must give the full way's results bit for bit, see every change the full way sees
(hyperparameters, training data, online edits), honour ``threads=``, and leave bad input
and non-finite output to the full way's checks and errors.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from threadpoolctl import threadpool_info, threadpool_limits

from l4acados.errors import NonFiniteError, ResidualDtypeError, ResidualShapeError

torch = pytest.importorskip("torch")
pytest.importorskip("gpytorch")

import _gp_factories as F  # noqa: E402

from l4acados.models.base import ResidualEvaluation  # noqa: E402
from l4acados.models.features import FeatureSelector  # noqa: E402
from l4acados.models.gp import _native  # noqa: E402
from l4acados.models.gp._threads import ThreadLimit  # noqa: E402
from l4acados.models.gpytorch import (  # noqa: E402
    GPyTorchResidualModel,
    OnlineLearningStrategy,
)


def _quick_or_skip(gp: GPyTorchResidualModel, z: np.ndarray):
    gp.evaluate(z, covariance=True)
    quick = gp._quick.get(z.shape)
    if quick is None:
        if _native.library() is None or _native.blas_pointers() is None:
            pytest.skip("no compiled whole prediction here (compiler or BLAS entry points)")
        raise AssertionError("expected a quick call after a fast-path evaluation")
    return quick


def _z(n: int = 6, nz: int = 3, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-1, 1, (n, nz))


def _full(gp: GPyTorchResidualModel, z: np.ndarray, **kw):
    """The full way (no quick call), the reference."""
    saved, gp._quick = gp._quick, {}
    try:
        return gp.evaluate(z.copy(), **kw)
    finally:
        gp._quick = saved


def _same(a, b) -> None:
    for x, y in ((a.value, b.value), (a.jacobian, b.jacobian), (a.covariance, b.covariance)):
        if x is None or y is None:
            assert x is None and y is None
        else:
            np.testing.assert_array_equal(x, y)


def _calls(quick, monkeypatch) -> list:
    """Count the compiled calls of ``quick`` (a spy around its function)."""
    seen: list = []
    original = quick.fused

    def spy(*args):
        seen.append(args)
        return original(*args)

    monkeypatch.setattr(quick, "fused", spy)
    return seen


@pytest.mark.parametrize("noise", [False, True])
@pytest.mark.parametrize("selector", [None, [2, 0]])
def test_quick_call_equals_the_full_way(noise, selector, monkeypatch):
    model, lik = F.make_gp("multitask", "rbf", n=15, nf=3 if selector is None else 2)
    sel = None if selector is None else FeatureSelector(selector, nz=3)
    gp = GPyTorchResidualModel(model, lik, feature_selector=sel,
                               include_likelihood_noise=noise)
    z = _z()
    quick = _quick_or_skip(gp, z)
    seen = _calls(quick, monkeypatch)
    for jac in (True, False):
        for cov in (True, False):
            out = gp.evaluate(z, jacobian=jac, covariance=cov)
            _same(out, _full(gp, z, jacobian=jac, covariance=cov))
    assert len(seen) == 4  # all four went the quick way
    a, b = gp.evaluate(z, covariance=True), gp.evaluate(z, covariance=True)
    assert type(a) is ResidualEvaluation and a.hessian is None
    for x, y in ((a.value, b.value), (a.jacobian, b.jacobian), (a.covariance, b.covariance)):
        # fresh arrays of their own: neither the next call's nor the plan's buffer
        assert x.flags.owndata and x.flags.c_contiguous and x.flags.writeable
        assert x.dtype == np.float64 and not np.shares_memory(x, y)
        assert not np.shares_memory(x, quick.plan.obuf)
    with pytest.raises(dataclasses.FrozenInstanceError):  # as one __init__ makes
        a.value = b.value
    a.value[...] = np.nan  # the caller's to change: the next call is not affected
    _same(gp.evaluate(z, covariance=True), b)


def test_quick_call_reads_the_stage_inputs_of_each_call(monkeypatch):
    """z goes through the quick call's own input buffer: one array rewritten in place
    between calls (every stage, the last one alone) gives each call's full-way result,
    and neither the caller's z nor the outputs share memory with that buffer."""
    model, lik = F.make_gp("multitask", "rbf", n=15)
    gp = GPyTorchResidualModel(model, lik)
    z = _z(seed=1)
    quick = _quick_or_skip(gp, z)
    seen = _calls(quick, monkeypatch)
    rng = np.random.default_rng(2)
    for change in ("all", "last", "all"):
        if change == "all":
            z[...] = rng.uniform(-1, 1, z.shape)
        else:
            z[-1] += 0.25
        out = gp.evaluate(z, covariance=True)
        _same(out, _full(gp, z, covariance=True))
        for x in (out.value, out.jacobian, out.covariance):
            assert not np.shares_memory(x, quick.zbuf)
        assert not np.shares_memory(z, quick.zbuf)
    assert len(seen) == 3  # all went the quick way


def test_quick_call_sees_hyperparameter_and_data_changes():
    model, lik = F.make_gp("multitask", "rbf", n=15)
    gp = GPyTorchResidualModel(model, lik)
    z = _z()
    _quick_or_skip(gp, z)

    def check():
        out = gp.evaluate(z, covariance=True)
        fresh = GPyTorchResidualModel(model, lik).evaluate(z, covariance=True)
        np.testing.assert_allclose(out.value, fresh.value, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(out.covariance, fresh.covariance, rtol=1e-12, atol=1e-14)
        return out

    before = gp.evaluate(z, covariance=True).value.copy()
    model.covar_module.base_kernel.raw_lengthscale.data.mul_(1.3)  # a .data write
    assert not np.allclose(check().value, before)
    before = gp.evaluate(z, covariance=True).value.copy()
    model.train_targets.add_(0.5)  # in place: the version counter
    assert not np.allclose(check().value, before)
    x, y = model.train_inputs[0], model.train_targets
    before = gp.evaluate(z, covariance=True).value.copy()
    model.set_train_data(x[:10].clone(), y[:10].clone(), strict=False)  # new tensors
    assert not np.allclose(check().value, before)


def test_quick_call_follows_online_point_changes():
    model, lik = F.make_gp("batch", "rbf", n=12)
    gp = GPyTorchResidualModel(model, lik, data_strategy=OnlineLearningStrategy(14, seed=0))
    z = _z()
    _quick_or_skip(gp, z)
    rng = np.random.default_rng(3)
    for _ in range(6):  # two appends up to capacity, then replacements
        x_new = rng.uniform(-1, 1, 3)
        gp.process(x_new, np.sin(x_new[:2]))
        out = gp.evaluate(z, covariance=True)
        x, y = gp.training_data
        m2, l2 = F.make_gp("batch", "rbf", n=12)
        m2.set_train_data(torch.from_numpy(x), torch.from_numpy(y.T.copy()), strict=False)
        ref = GPyTorchResidualModel(m2, l2).evaluate(z, covariance=True)
        np.testing.assert_allclose(out.value, ref.value, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(out.jacobian, ref.jacobian, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(out.covariance, ref.covariance, rtol=1e-9, atol=1e-12)
    assert gp._quick.get(z.shape) is not None


def test_quick_call_leaves_bad_input_to_the_full_checks():
    model, lik = F.make_gp("multitask", "rbf", n=15, nf=2)
    gp = GPyTorchResidualModel(model, lik, feature_selector=FeatureSelector([2, 0], nz=3))
    z = _z()
    _quick_or_skip(gp, z)
    for row in range(z.shape[0]):  # every position mod 4 (the compiled test's sums)
        for cov in (False, True):
            bad = z.copy()
            bad[row, 1] = np.nan  # a column the GP does not see: still an input error
            with pytest.raises(NonFiniteError, match=rf"input z.*index \({row}, 1\)"):
                gp.evaluate(bad, covariance=cov)
    bad = z.copy()
    bad[2, 0] = np.inf
    with pytest.raises(NonFiniteError, match=r"input z.*index \(2, 0\)"):
        gp.evaluate(bad, covariance=True)
    with pytest.raises(ResidualShapeError):
        gp.evaluate(z[:, :2].copy())
    with pytest.raises(ResidualDtypeError):
        gp.evaluate(z.astype(np.complex128))
    f32 = gp.evaluate(z.astype(np.float32), covariance=True)  # converted, as before
    _same(f32, _full(gp, z.astype(np.float32).astype(np.float64), covariance=True))


@pytest.mark.filterwarnings("ignore:invalid value:RuntimeWarning")
def test_quick_call_leaves_non_finite_output_to_the_full_checks(monkeypatch):
    model, lik = F.make_gp("multitask", "rbf", n=15)
    gp = GPyTorchResidualModel(model, lik)
    z = _z()
    quick = _quick_or_skip(gp, z)
    seen = _calls(quick, monkeypatch)
    plan = gp._exact._plans[z.shape[0]]
    plan.terms.abt[0, 0, 3] = np.inf  # the state unchanged, a weight not finite
    with pytest.raises(NonFiniteError, match="value"):
        gp.evaluate(z)
    assert seen  # the quick call ran, found it and left it to the full way
    plan.terms.abt[0, 0, 3] = 0.0
    plan.terms.abt[0, 1, 3] = np.nan  # the Jacobian only
    gp.evaluate(z, jacobian=False)
    with pytest.raises(NonFiniteError, match="jacobian"):
        gp.evaluate(z)
    plan.terms.abt[0, 1, 3] = 0.0
    plan.terms.u[1, 2, 5] = np.nan  # the covariance only
    gp.evaluate(z)
    with pytest.raises(NonFiniteError, match="covariance"):
        gp.evaluate(z, covariance=True)


def _blas_threads() -> list[int]:
    return [i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"]


def test_quick_call_applies_the_thread_limit(monkeypatch):
    model, lik = F.make_gp("multitask", "rbf", n=15)
    gp = GPyTorchResidualModel(model, lik, threads=1)
    z = _z()
    quick = _quick_or_skip(gp, z)
    seen: list = []
    original = quick.fused

    def spy(*args):
        seen.append(_blas_threads())
        return original(*args)

    monkeypatch.setattr(quick, "fused", spy)
    torch_before = torch.get_num_threads()
    torch.set_num_threads(1)  # only the BLAS libraries' numbers differ from the limit
    try:
        with threadpool_limits(2, user_api="blas"):
            outside = _blas_threads()
            assert not gp._threads.settled()
            gp.evaluate(z, covariance=True)
            assert seen[-1] == [1] * len(outside)
            assert _blas_threads() == outside
        with threadpool_limits(1, user_api="blas"):
            assert gp._threads.settled()
            gp.evaluate(z, covariance=True)
            assert seen[-1] == [1] * len(outside)
    finally:
        torch.set_num_threads(torch_before)
    assert len(seen) == 2


def test_thread_limit_settled():
    assert ThreadLimit(None).settled()
    lim = ThreadLimit(1)
    with threadpool_limits(2, user_api="blas"):
        assert not lim.settled()
        with lim:
            assert lim.settled()  # inside the block
        assert not lim.settled()


def test_quick_call_after_the_training_set_emptied_gives_the_prior():
    model, lik = F.make_gp("multitask", "rbf", n=3)
    gp = GPyTorchResidualModel(model, lik, data_strategy=OnlineLearningStrategy(5, seed=0))
    z = _z()
    _quick_or_skip(gp, z)
    for _ in range(3):
        gp.training_set.remove(0)
    out = gp.evaluate(z, covariance=True)  # no data: the prior
    np.testing.assert_allclose(out.value, np.broadcast_to(gp._exact.mean, out.value.shape))
    np.testing.assert_array_equal(out.jacobian, 0.0)
    x_new = np.array([0.1, -0.2, 0.3])
    gp.process(x_new, np.array([0.5, -0.5]))
    _same(gp.evaluate(z, covariance=True), _full(gp, z, covariance=True))


def test_training_set_edits_refuse_bad_points():
    """A NaN target would spoil every later prediction (the next evaluate raised); a bool or
    float index was taken as an int: refused at the edit, the training set unchanged."""
    model, lik = F.make_gp("multitask", "rbf", n=3)
    gp = GPyTorchResidualModel(model, lik)
    n = gp.training_set.size
    x = np.array([0.1, -0.2, 0.3])
    with pytest.raises(NonFiniteError, match="training set targets: expected finite"):
        gp.training_set.append(x, np.array([np.nan, 0.0]))
    with pytest.raises(TypeError, match="training set features: expected real numbers"):
        gp.training_set.append(None, np.zeros(2))
    for bad in (True, 1.5, np.inf):
        with pytest.raises(TypeError, match="training set index: expected an int"):
            gp.training_set.remove(bad)
    assert gp.training_set.size == n
    gp.evaluate(_z(), covariance=True)  # (still a good model)


def test_quick_call_is_made_again_for_a_new_plan(monkeypatch):
    """Appends beyond the buffers (they grow by doubling: new plans) and a hyperparameter
    change (a new posterior): the next calls take the quick way again."""
    model, lik = F.make_gp("multitask", "rbf", n=4)
    gp = GPyTorchResidualModel(model, lik)
    z = _z()
    first = _quick_or_skip(gp, z)
    rng = np.random.default_rng(2)
    for _ in range(6):
        x_new = rng.uniform(-1, 1, 3)
        gp.training_set.append(x_new, np.sin(x_new[:2]))
        gp.evaluate(z, covariance=True)
        quick = gp._quick[z.shape]
        seen = _calls(quick, monkeypatch)
        _same(gp.evaluate(z, covariance=True), _full(gp, z, covariance=True))
        assert len(seen) == 1
    assert quick is not first
    model.covar_module.base_kernel.raw_lengthscale.data.mul_(0.9)
    gp.evaluate(z, covariance=True)
    quick = gp._quick[z.shape]
    assert quick.post is gp._exact
    seen = _calls(quick, monkeypatch)
    gp.evaluate(z, covariance=True)
    assert len(seen) == 1
