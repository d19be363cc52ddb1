"""The learned-constraint example runs in quick mode: two zoGPMPCs with a GP keep-out row,
a table, JSON, markdown and a PNG (the claim is measured by the full run and reported, not
asserted here: two short runs say nothing about a violation rate)."""

from __future__ import annotations

import json

import numpy as np

from _cli import run_cli
from l4acados.examples.learned_constraint import main as example
from l4acados.examples.learned_constraint.problem import initial_guess, true_distance


def test_quick_mode(tmp_path):
    out = tmp_path / "out"
    stdout = run_cli(["learned-constraint", "--quick", "--no-progress", "--out", str(out)],
                     tmp_path).stdout
    assert "worst-step violation rate" in stdout and ("PASS" in stdout or "MISS" in stdout)
    summary = json.loads((out / "learned_constraint.json").read_text())
    assert (out / "learned_constraint.png").stat().st_size > 10_000
    assert (out / "learned_constraint.md").read_text().strip() == example.table(summary)
    rows = summary["controllers"]
    assert set(rows) == set(example.CONTROLLERS)
    for r in rows.values():
        assert np.isfinite(r["cost_mean"]) and r["ms_per_step"] > 0
        assert r["failed_solves"] == 0
        assert len(r["per_step_violation_rate"]) == summary["settings"]["steps"]
    # the GP's variance moves the learned row further in than the state covariance alone
    assert (rows["mean + GP variance"]["beta_stage1_mean"]
            > rows["mean only"]["beta_stage1_mean"] + 1e-3)


def test_the_initial_guess_passes_above_the_disc():
    X, _ = initial_guess()
    assert true_distance(X[:, :2]).min() > 0.0
