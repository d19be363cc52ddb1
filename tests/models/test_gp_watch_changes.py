"""``GPyTorchResidualModel(watch_changes=False)``: the GPyTorch model taken as frozen
between calls. Its predictions are the watching model's, bit for bit, also through online
edits made through l4acados; changes made to the GPyTorch modules directly are seen only
after ``reset_cache()`` (with ``watch_changes=True`` at the next call)."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("gpytorch")

import _gp_factories as F  # noqa: E402

from l4acados.models.gpytorch import (  # noqa: E402
    GPyTorchResidualModel,
    OnlineLearningStrategy,
    SubsetOfRegressors,
)

Z = np.random.default_rng(5).uniform(-1.0, 1.0, (7, 3))


def _same(a, b):
    for x, y in zip((a.value, a.jacobian, a.covariance), (b.value, b.jacobian, b.covariance),
                    strict=True):
        np.testing.assert_array_equal(x, y)


def _pair(layout="batch", **kw):
    model, lik = F.make_gp(layout, "rbf", n=25)
    return (model, lik, GPyTorchResidualModel(model, lik, **kw),
            GPyTorchResidualModel(model, lik, watch_changes=False, **kw))


@pytest.mark.parametrize("kw", [{}, {"approximation": SubsetOfRegressors(num_inducing=6)}],
                         ids=["exact", "sor"])
def test_frozen_model_predicts_as_the_watching_one(kw):
    _, _, watching, frozen = _pair(**kw)
    assert watching.watch_changes and not frozen.watch_changes
    for _ in range(3):  # first call, then the quick call
        _same(frozen.evaluate(Z, covariance=True), watching.evaluate(Z, covariance=True))


def test_direct_changes_are_seen_after_reset_cache_only():
    model, lik, watching, frozen = _pair()
    before = frozen.evaluate(Z, covariance=True)
    with torch.no_grad():  # a hyperparameter changed in place on the GPyTorch side
        model.covar_module.base_kernel.raw_lengthscale.add_(0.3)
    after = watching.evaluate(Z, covariance=True)
    assert np.abs(after.value - before.value).max() > 1e-3  # the change matters
    _same(frozen.evaluate(Z, covariance=True), before)  # frozen: the model as it was
    frozen.reset_cache()
    _same(frozen.evaluate(Z, covariance=True), after)
    x, y = F.training_data(12, 3, 2, seed=9)  # new training data
    model.set_train_data(torch.from_numpy(x), torch.from_numpy(y).T.contiguous(),
                         strict=False)
    new = watching.evaluate(Z, covariance=True)
    assert np.abs(new.value - after.value).max() > 1e-3
    _same(frozen.evaluate(Z, covariance=True), after)
    frozen.reset_cache()
    _same(frozen.evaluate(Z, covariance=True), new)


def test_online_edits_through_l4acados_are_seen_when_frozen():
    """The online GP changes its own data (rank-one updates): the frozen model follows
    them exactly as the watching one does."""
    models = []
    for watch in (True, False):
        model, lik = F.make_gp("batch", "rbf", n=25)
        models.append(GPyTorchResidualModel(model, lik, watch_changes=watch,
                                            data_strategy=OnlineLearningStrategy(27, seed=3)))
    rng = np.random.default_rng(2)
    for _ in range(6):  # two appends, then replacements
        x = rng.uniform(-1.0, 1.0, 3)
        y = np.sin(x[:2])
        for m in models:
            m.process(x, y)
        _same(models[1].evaluate(Z, covariance=True), models[0].evaluate(Z, covariance=True))
    assert models[1].training_data[0].shape == (27, 3)
    np.testing.assert_array_equal(models[1].training_data[0], models[0].training_data[0])


def test_watch_changes_must_be_a_bool():
    model, lik = F.make_gp("batch", "rbf", n=5)
    with pytest.raises(TypeError, match="watch_changes: expected a bool"):
        GPyTorchResidualModel(model, lik, watch_changes="no")
