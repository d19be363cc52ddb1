"""The learned-terminal-cost example runs in quick mode: samples, a value network that fits
them, three closed loops, a table, JSON and a PNG (the claim itself is measured by the full
run and reported, not asserted here: quick mode trains on a few dozen samples)."""

from __future__ import annotations

import json

import numpy as np

from _cli import run_cli
from l4acados.examples.learned_terminal_cost import main as example
from l4acados.examples.learned_terminal_cost.problem import X_HANGING, swingup_ocp
from l4acados.examples.learned_terminal_cost.value import ValueNetwork


def test_quick_mode(tmp_path):
    # a subprocess, as a user runs it: exit status 0, the table, no acados C lines on stdout
    out = tmp_path / "out"
    stdout = run_cli(["learned-terminal-cost", "--quick", "--no-progress", "--out", str(out)],
                     tmp_path).stdout
    assert "cost ratio" in stdout
    summary = data = json.loads((out / "learned_terminal_cost.json").read_text())
    tmp_path = out
    assert (tmp_path / "learned_terminal_cost.png").stat().st_size > 10_000
    assert data["controllers"].keys() == summary["controllers"].keys()
    assert len(summary["controllers"]) == 3
    fit = summary["fit"]
    assert fit["samples"] >= 30 and fit["rel_rms_train"] < 0.5
    for row in summary["controllers"].values():
        assert np.isfinite(row["cost"]) and row["ms_per_step"] > 0
    long_ = summary["controllers"][f"long N={example.N_LONG}"]
    assert long_["success"] == "1/1" and long_["failed_solves"] == 0  # the teacher works
    text = example.table(summary)
    assert "cost ratio" in text and ("PASS" in text or "MISS" in text)


def test_value_network_is_a_sum_of_squares():
    net = ValueNetwork(k=4)
    import torch

    x = torch.tensor(np.stack([X_HANGING, np.zeros(4)]))
    r = net(x)
    assert r.shape == (2, 4)
    torch.testing.assert_close(net.value(x), 0.5 * (r**2).sum(1))
    ocp = swingup_ocp(10, learned_rows=4)
    assert ocp.cost.cost_type_e == "NONLINEAR_LS" and ocp.model.cost_y_expr_e.shape == (4, 1)
