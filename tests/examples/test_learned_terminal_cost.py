"""The learned-terminal-cost example: its label is the long horizon's tail (the principle of
optimality, checked against a solver of the tail horizon), its fit fits, and quick mode runs:
samples, one aggregation round, three closed loops, a table, JSON and a PNG (the claim itself
is measured by the full run and reported, not asserted here: quick mode trains on a few dozen
samples)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from _cli import run_cli
from l4acados.examples.learned_terminal_cost import main as example
from l4acados.examples.learned_terminal_cost.problem import X_HANGING, Q, swingup_ocp
from l4acados.examples.learned_terminal_cost.value import ValueNetwork, tail_sample, train_value


def test_quick_mode(tmp_path):
    # a subprocess, as a user runs it: exit status 0, the table, no acados C lines on stdout
    out = tmp_path / "out"
    stdout = run_cli(["learned-terminal-cost", "--quick", "--no-progress", "--out", str(out)],
                     tmp_path).stdout
    assert "cost ratio" in stdout and "SQP iter/step" in stdout
    summary = json.loads((out / "learned_terminal_cost.json").read_text())
    assert (out / "learned_terminal_cost.png").stat().st_size > 10_000
    assert len(summary["controllers"]) == 3
    fit = summary["fit"]
    assert fit["samples_teacher"] >= 30 and fit["samples_aggregated"] >= 30
    assert fit["samples"] == (fit["samples_teacher"] + fit["samples_perturbed"]
                              + fit["samples_aggregated"])
    assert [r["round"] for r in fit["rounds"]] == [0, 1]
    assert fit["rel_rms_train"] < 0.3
    for row in summary["controllers"].values():
        assert np.isfinite(row["cost"]) and row["ms_per_step"] > 0
        assert 0 < row["acados_ms_per_step"] <= row["ms_per_step"] and row["sqp_iter"] >= 1
    long_ = summary["controllers"][f"long N={example.N_LONG}"]
    assert long_["success"] == "1/1" and long_["failed_solves"] == 0  # the teacher works
    text = example.table(summary)
    assert "cost ratio" in text and ("PASS" in text or "MISS" in text)


@pytest.fixture(scope="module")
def long_and_tail():
    # ctypes, as in quick mode: test_quick_mode's builds (the same C solver as with Cython)
    return (example.PlainMPC(example.N_LONG, use_cython=False),
            example.PlainMPC(example.N_TAIL, use_cython=False))


def test_label_is_the_optimal_cost_of_the_tail_horizon(long_and_tail):
    # J*_40(x0) = stage costs of the first N_SHORT steps + J*_30(x_10): the label V is fitted
    # to (the plan's tail cost at its x_10) is what a 30-step solver finds from x_10
    long_, tail = long_and_tail
    x0 = X_HANGING + np.array([0.1, -0.2, 0.1, 0.3])
    long_.reset(x0)
    _, ok = long_.step(x0)
    assert ok
    X, U = long_.plan()
    x_all, j_all = tail_sample(X, U, 0)
    np.testing.assert_array_equal(x_all, x0)
    assert j_all == pytest.approx(float(long_.solver.get_cost()), rel=1e-12)
    xs, js = tail_sample(X, U, example.N_SHORT)
    np.testing.assert_array_equal(xs, X[example.N_SHORT])
    assert js > 0.5 * X[-1] @ Q @ X[-1] + 1.0  # stage costs on top of the terminal cost
    # from a disturbed copy of the plan's tail the tail solver converges back to it (the
    # problem is not convex: from a cold start at x_10 it finds a worse local optimum, which
    # is why the example warm-starts its labels)
    rng = np.random.default_rng(0)
    n = example.N_SHORT
    tail.warm(X[n:] + rng.normal(0, 0.05, X[n:].shape), U[n:] + rng.normal(0, 0.2, U[n:].shape))
    j_tail, ok = tail.cost_to_go(xs)
    assert ok
    assert j_tail == pytest.approx(js, rel=1e-6)
    Xt, _ = tail.plan()
    np.testing.assert_allclose(Xt, X[n:], atol=1e-4)


def test_train_value_fits_a_known_value():
    # a smooth, non-quadratic 'value' of the swing-up's state; the fit must get it within a
    # few percent (a fit that does not move from its initial weights is off by ~100 %)
    rng = np.random.default_rng(3)
    X = X_HANGING + rng.uniform([-1, -3, -2, -4], [1, 1, 2, 4], size=(300, 4))
    J = 3 * (1 - np.cos(X[:, 1])) + 0.5 * X[:, 0] ** 2 + 0.1 * X[:, 2] ** 2 + 0.05 * X[:, 3] ** 2
    net, fit = train_value(X, J, iterations=300, width=32)
    assert fit["samples"] == 300
    assert fit["rel_rms_train"] < 0.05 and fit["rel_rms_heldout"] < 0.1
    with torch.no_grad():
        v = net.value(torch.tensor(X)).numpy()
    assert np.sqrt(np.mean((v - J) ** 2)) / np.sqrt(np.mean(J**2)) < 0.1


def test_value_network_is_a_sum_of_squares():
    net = ValueNetwork(k=4)
    x = torch.tensor(np.stack([X_HANGING, np.zeros(4)]))
    r = net(x)
    assert r.shape == (2, 4)
    torch.testing.assert_close(net.value(x), 0.5 * (r**2).sum(1))
    ocp = swingup_ocp(10, learned_rows=4)
    assert ocp.cost.cost_type_e == "NONLINEAR_LS" and ocp.model.cost_y_expr_e.shape == (4, 1)
