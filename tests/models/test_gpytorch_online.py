"""Online GP (rank-one Cholesky up/downdates) and the data strategies."""

from __future__ import annotations

import os

import numpy as np
import pytest

torch = pytest.importorskip("torch")
gpytorch = pytest.importorskip("gpytorch")

import _gp_factories as F  # noqa: E402  (sibling module; pytest puts tests/models on sys.path)

from l4acados.errors import NonFiniteError, ShapeError  # noqa: E402
from l4acados.models.gp import _cholesky as chol  # noqa: E402
from l4acados.models.gp._posterior import ExactPosterior  # noqa: E402
from l4acados.models.gpytorch import (  # noqa: E402
    VOID_DATA_STRATEGY,
    GPyTorchResidualModel,
    OnlineLearningStrategy,
    RecordDataStrategy,
    UnsupportedGPModelError,
    VoidDataStrategy,
    load_records,
    residual_targets,
)

TOL = 1e-8


# --- Cholesky primitives ------------------------------------------------------------------------


def _spd(rng, b, n):
    a = rng.standard_normal((b, n, n))
    return a @ a.transpose(0, 2, 1) / n + 0.05 * np.eye(n)


def _upper(k):
    return np.ascontiguousarray(np.linalg.cholesky(k).transpose(0, 2, 1))


def _solve_lt(u, r):
    return np.stack([np.linalg.solve(u[j].T, r[j]) for j in range(u.shape[0])])


@pytest.mark.parametrize("n", [12, 40])  # one partial block; several blocks of 16 rows
def test_rank_one_update_append_delete_replace(n):
    rng = np.random.default_rng(n)
    k = _spd(rng, 3, n)
    u = _upper(k)
    r = rng.standard_normal((3, n + 1))  # right-hand sides, carried as w = U^{-T} r
    x = rng.standard_normal((3, n))
    v = u.copy()
    carried = chol.cholesky_update_(v, x, rhs=_solve_lt(u, r[:, :n]))
    np.testing.assert_allclose(v, _upper(k + np.einsum("bi,bj->bij", x, x)), atol=1e-11)
    np.testing.assert_allclose(carried, _solve_lt(v, r[:, :n]), atol=1e-11)
    big = _spd(rng, 3, n + 1)
    small = _upper(big[:, :n, :n])
    grown, w = chol.cholesky_append(small, big[:, n, :n], big[:, n, n],
                                    w=_solve_lt(small, r[:, :n]), r_new=r[:, n])
    np.testing.assert_allclose(grown, _upper(big), atol=1e-11)
    np.testing.assert_allclose(w, _solve_lt(grown, r), atol=1e-11)
    for i in (0, n // 2 - 1, n - 1):
        keep = np.delete(np.arange(n), i)
        shrunk, w = chol.cholesky_delete(u, i, w=_solve_lt(u, r[:, :n]))
        np.testing.assert_allclose(shrunk, _upper(k[:, keep][:, :, keep]), atol=1e-11)
        np.testing.assert_allclose(w, _solve_lt(shrunk, r[:, keep]), atol=1e-11)
        # replace: point i out, the last point of `big` in
        order = np.append(keep, n)
        f = _upper(big[:, :n, :n])
        w = chol.cholesky_replace_(f, i, big[:, n, keep], big[:, n, n],
                                   w=_solve_lt(f, r[:, :n]), r_new=r[:, n])
        np.testing.assert_allclose(f, _upper(big[:, order][:, :, order]), atol=1e-11)
        np.testing.assert_allclose(w, _solve_lt(f, r[:, order]), atol=1e-11)
    with pytest.raises(np.linalg.LinAlgError, match="positive definite"):
        chol.cholesky_append(u, k[:, 0, :], np.zeros(3))  # a duplicate with zero noise


# --- online GP vs refit -------------------------------------------------------------------------


def _stream(rng, n, nf=3, ng=2):
    x = rng.uniform(-2, 2, (n, nf))
    return x, F.target_function(x, ng) + 0.05 * rng.standard_normal((n, ng))


def _refit(gp):
    """A from-scratch posterior on the model's current training set."""
    x, y = gp.training_data
    cf = gp._cf
    return ExactPosterior.fit(cf.kernel, cf.mean, cf.noise, x, y)


@pytest.mark.parametrize("layout,selection", [("multitask", "random"), ("list", "newest"),
                                              ("batch", "random")])
def test_online_updates_equal_refit(layout, selection, monkeypatch):
    model, lik = F.make_gp(layout, "matern52", n=30)
    gp = GPyTorchResidualModel(model, lik,
                               data_strategy=OnlineLearningStrategy(36, selection, seed=1))
    z = np.random.default_rng(4).uniform(-2, 2, (5, 3))
    gp.evaluate(z)
    fits = []
    monkeypatch.setattr(ExactPosterior, "fit", classmethod(
        lambda cls, *a, **k: fits.append(1) or pytest.fail("refactorized")))
    xs, ys = _stream(np.random.default_rng(2), 15)
    for i in range(15):
        gp.process(xs[i], ys[i])
        if i in (2, 14):
            gp.training_set.remove(3)  # a plain removal too
    assert not fits and gp.training_data[0].shape == (35, 3)
    monkeypatch.undo()
    ref = _refit(gp)
    np.testing.assert_allclose(gp._exact.u, ref.u, atol=1e-10)
    ev = gp.evaluate(z, covariance=True)
    mu, grad, var = ref.predict_reference(z, jacobian=True, variance=True)
    np.testing.assert_allclose(ev.value, mu.T, atol=TOL)
    np.testing.assert_allclose(ev.jacobian, grad.transpose(1, 0, 2), atol=TOL)
    np.testing.assert_allclose(np.diagonal(ev.covariance, axis1=1, axis2=2), var.T, atol=TOL)


def test_online_data_is_written_back_and_matches_gpytorch():
    model, lik = F.make_gp("multitask", "rbf", n=6)
    gp = GPyTorchResidualModel(model, lik, data_strategy=OnlineLearningStrategy(9, "newest"))
    xs, ys = _stream(np.random.default_rng(3), 7)
    for x, y in zip(xs, ys, strict=True):
        gp.process(x, y)
    x_train, y_train = gp.training_data
    np.testing.assert_array_equal(x_train[-7:], xs)  # newest kept, in order
    np.testing.assert_array_equal(model.train_inputs[0].numpy(), x_train)
    np.testing.assert_array_equal(model.train_targets.numpy(), y_train)
    z = np.random.default_rng(5).uniform(-2, 2, (4, 3))
    ev = gp.evaluate(z, covariance=True)
    mean, var = F.gpytorch_predict(model, lik, z)
    np.testing.assert_allclose(ev.value, mean, atol=TOL)
    np.testing.assert_allclose(np.diagonal(ev.covariance, axis1=1, axis2=2), var, atol=TOL)


def test_online_from_no_data_and_shrinking_start():
    model, lik = F.make_gp("single", "matern32", n=0)
    gp = GPyTorchResidualModel(model, lik, data_strategy=OnlineLearningStrategy(4, seed=0))
    xs, ys = _stream(np.random.default_rng(6), 6, ng=1)
    gp.process(xs, ys)  # several points at once
    assert gp.training_data[0].shape == (4, 3)
    ref = _refit(gp)
    z = xs[:3] + 0.1
    mean_ref = ref.predict_reference(z, jacobian=False, variance=False)[0]
    np.testing.assert_allclose(gp.evaluate(z).value, mean_ref.T, atol=TOL)
    big, blik = F.make_gp("multitask", "rbf", n=20)
    shrink = GPyTorchResidualModel(big, blik, data_strategy=OnlineLearningStrategy(10, seed=0))
    shrink.process(xs[0], np.zeros(2))
    assert shrink.training_data[0].shape == (10, 3)
    np.testing.assert_allclose(shrink._exact.u, _refit(shrink).u, atol=1e-10)


def test_online_on_the_generic_path():
    model, lik = F.make_gp("multitask", "periodic", n=5)
    gp = GPyTorchResidualModel(model, lik, data_strategy=OnlineLearningStrategy(6, seed=0))
    xs, ys = _stream(np.random.default_rng(7), 3)
    z = xs + 0.05
    gp.evaluate(z)
    for x, y in zip(xs, ys, strict=True):
        gp.process(x, y)
    assert gp.path == "generic" and model.train_inputs[0].shape == (6, 3)
    np.testing.assert_allclose(gp.evaluate(z).value, F.gpytorch_predict(model, lik, z)[0],
                               atol=TOL)


def test_online_needs_shared_inputs():
    m0, _ = F.make_gp("single", "rbf", seed=0)
    m1, _ = F.make_gp("single", "rbf", seed=1)
    gp = GPyTorchResidualModel([m0, m1], data_strategy=OnlineLearningStrategy(50))
    with pytest.raises(UnsupportedGPModelError, match="shared"):
        gp.process(np.zeros(3), np.zeros(2))


# --- targets and strategies ---------------------------------------------------------------------


def test_residual_targets_pseudo_inverse():
    rng = np.random.default_rng(0)
    b = rng.standard_normal((4, 2))
    y = rng.standard_normal((5, 2))
    f = rng.standard_normal((5, 4))
    np.testing.assert_allclose(residual_targets(f + y @ b.T, f, b), y, atol=1e-12)
    np.testing.assert_allclose(residual_targets(f[0] + b @ y[0], f[0], b), y[0], atol=1e-12)
    with pytest.raises(ShapeError, match=r"expected equal shapes \(4,\) or \(n, 4\)"):
        residual_targets(np.zeros(3), np.zeros(3), b)
    with pytest.raises(ShapeError, match="B_d"):
        residual_targets(np.zeros(4), np.zeros(4), np.zeros(4))
    # non-finite input, B_d included (also right after a finite B_d of its shape was used)
    for bad in (np.inf, np.nan):
        b_bad = b.copy()
        b_bad[1, 0] = bad
        with pytest.raises(NonFiniteError, match="B_d"):
            residual_targets(f[0], f[0], b_bad)
        f_bad = f[0].copy()
        f_bad[2] = bad
        with pytest.raises(NonFiniteError, match="x_next"):
            residual_targets(f_bad, f[0], b)
    np.testing.assert_allclose(residual_targets(f + y @ b.T, f, b), y, atol=1e-12)


def test_void_default_and_record(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert isinstance(VOID_DATA_STRATEGY, VoidDataStrategy)
    model, lik = F.make_gp("multitask", "rbf", n=5)
    plain = GPyTorchResidualModel(model, lik)
    assert plain.data_strategies == (VOID_DATA_STRATEGY,)
    plain.process(np.zeros(3), np.zeros(2))
    assert plain.training_data[0].shape == (5, 3)

    path = tmp_path / "rec" / "data.npz"
    rec = RecordDataStrategy(path, flush_every=2)
    online = OnlineLearningStrategy(10, seed=0)
    gp = GPyTorchResidualModel(model, lik, data_strategy=[rec, online])
    b_d = np.array([[1.0, 0.0], [0.0, 2.0], [0.0, 0.0]])
    rng = np.random.default_rng(1)
    targets = []
    for _ in range(3):
        z, f_xu, y = rng.standard_normal(3), rng.standard_normal(3), rng.standard_normal(2)
        targets.append(gp.record_datapoint(z, f_xu + b_d @ y, f_xu, b_d)[0])
        np.testing.assert_allclose(targets[-1], y, atol=1e-12)
    features, saved = load_records(path)  # flushed after 2 points
    assert features.shape == (2, 3) and saved.shape == (2, 2)
    rec.flush()
    features, saved = load_records(path)
    np.testing.assert_allclose(saved, np.array(targets), atol=1e-12)
    assert gp.training_data[0].shape == (8, 3)
    again = RecordDataStrategy(path)  # appends to the existing file
    assert again.num_records == 3
    assert sorted(os.listdir(tmp_path)) == ["rec"]  # nothing in the working directory
    assert sorted(os.listdir(tmp_path / "rec")) == ["data.npz"]
    with pytest.raises(ValueError, match=".npz"):
        RecordDataStrategy(tmp_path / "data.csv")


def test_strategy_arguments():
    with pytest.raises(ValueError, match="max_points"):
        OnlineLearningStrategy(0)
    with pytest.raises(ValueError, match="selection"):
        OnlineLearningStrategy(5, "oldest")
    model, lik = F.make_gp("multitask", "rbf", n=5)
    with pytest.raises(TypeError, match="DataStrategy"):
        GPyTorchResidualModel(model, lik, data_strategy=[object()])
    gp = GPyTorchResidualModel(model, lik)
    with pytest.raises(ShapeError, match="process: y"):
        gp.process(np.zeros(3), np.zeros(3))


def _gpytorch_data(gp, model) -> tuple[np.ndarray, np.ndarray]:
    """The training set as the GPyTorch model(s) hold it, as ``(X (n, nf), Y (n, ng))``."""
    models = model if isinstance(model, list) else (
        list(model.models) if isinstance(model, gpytorch.models.IndependentModelList)
        else [model])
    x = models[0].train_inputs[0]
    x = (x[0] if x.dim() == 3 else x).numpy()
    if len(models) > 1:
        y = np.stack([m.train_targets.numpy() for m in models], 1)
    else:
        t = models[0].train_targets.numpy()
        y = t[:, None] if t.ndim == 1 else (t.T if gp._gp.layout == "batch" else t)
    return x.copy(), y.copy()


@pytest.mark.parametrize("layout,batched", [("multitask", False), ("batch", False),
                                            ("batch", True), ("single", False),
                                            ("list", False)])
def test_online_write_back_in_place_matches_gpytorch(layout, batched):
    """Replacements at capacity write into the model's own tensors in place
    (``GPyTorchGP.write_train_data``): GPyTorch's data and its own posterior follow every
    change (also when its prediction state was cached in between), a user's new training
    tensors are written into afterwards (not the old ones), a copy writes into its own."""
    import copy

    model, lik = F.make_gp(layout, "rbf", n=8, batched_inputs=batched)
    ng = 1 if layout == "single" else 2
    gp = GPyTorchResidualModel(model, lik, data_strategy=OnlineLearningStrategy(8, seed=2))
    z = np.random.default_rng(5).uniform(-2, 2, (4, 3))
    rng = np.random.default_rng(6)

    def step(g, m, lk, check_gpytorch):
        x = rng.uniform(-2, 2, 3)
        g.process(x, np.sin(x[:ng]))
        xg, yg = _gpytorch_data(g, m)
        xt, yt = g.training_data
        np.testing.assert_array_equal(xg, xt)
        np.testing.assert_array_equal(yg, yt)
        if check_gpytorch:  # GPyTorch's own prediction (caches its state) vs ours
            mean, var = F.gpytorch_predict(m, lk, z)
            ev = g.evaluate(z, covariance=True)
            np.testing.assert_allclose(ev.value, mean, atol=TOL)
            np.testing.assert_allclose(np.diagonal(ev.covariance, axis1=1, axis2=2), var,
                                       atol=TOL)

    for k in range(6):
        step(gp, model, lik, k % 2 == 1)
    assert gp._gp._installed is not None  # the in-place write is in use
    models = model if isinstance(model, list) else (
        list(model.models) if layout == "list" else [model])
    old = [(m.train_inputs[0], m.train_targets) for m in models]
    before = [(a.clone(), b.clone()) for a, b in old]
    xs, ys = gp.training_data  # the user installs new tensors with the same data
    for j, m in enumerate(models):
        yj = ys if layout == "multitask" else ys.T if layout == "batch" else ys[:, j]
        xj = torch.from_numpy(xs.copy())
        if m.train_inputs[0].dim() == 3:
            xj = xj.expand(ng, *xj.shape)
        m.set_train_data(xj, torch.from_numpy(np.ascontiguousarray(yj).copy()), strict=False)
    for k in range(3):
        step(gp, model, lik, k == 2)
    for (a, b), (a0, b0) in zip(old, before, strict=True):  # the old tensors untouched
        assert torch.equal(a, a0) and torch.equal(b, b0)
    twin = copy.deepcopy((gp, model, lik))
    for k in range(3):
        step(gp, model, lik, k == 2)
        step(*twin, k == 2)
    assert not np.array_equal(gp.training_data[0], twin[0].training_data[0])


def test_process_of_one_pair_checks_as_the_batch_way():
    """``process(z (nz,), y (ng,))`` of float64 arrays (the short way) rejects NaN / Inf
    in ``z`` or ``y`` with the batch way's error and changes the set as a ``(1, nz)`` batch."""
    from l4acados.models.features import FeatureSelector

    def build():
        model, lik = F.make_gp("multitask", "rbf", n=6, nf=2)
        return GPyTorchResidualModel(model, lik, feature_selector=FeatureSelector([2, 0], nz=3),
                                     data_strategy=OnlineLearningStrategy(7, seed=0))

    one, batch = build(), build()
    rng = np.random.default_rng(8)
    for _ in range(3):
        z, y = rng.uniform(-1, 1, 3), rng.uniform(-1, 1, 2)
        one.process(z, y)
        batch.process(z[None].copy(), y[None].copy())
    for a, b in zip(one.training_data, batch.training_data, strict=True):
        np.testing.assert_array_equal(a, b)
    size = one.training_set.size
    for bad_z, bad_y in ((np.array([0.1, np.nan, 0.2]), np.zeros(2)),  # a column not used
                         (np.zeros(3), np.array([np.inf, 0.0]))):
        with pytest.raises(NonFiniteError, match="process: [zy]"):
            one.process(bad_z, bad_y)
    with pytest.raises(ShapeError, match="process: y"):
        one.process(np.zeros(3), np.zeros(3))
    assert one.training_set.size == size
