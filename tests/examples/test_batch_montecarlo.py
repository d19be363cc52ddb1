"""The batched Monte-Carlo example in its quick mode (16 instances, 60 steps): the
residual model's claim holds, the reported rates are those of the trajectories.

The README's claim (residual vs nominal model: more instances stabilised, fewer with tip
violations) is asserted strictly here, together with a bound on the solver-failure rate
(the tip constraint is soft, so the QPs stay feasible after a true-system violation).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from _cli import run_cli
from l4acados.cli import main
from l4acados.examples.montecarlo import study

N_QUICK, STEPS_QUICK = study.QUICK


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    # a subprocess, as a user runs it: exit status 0, no acados C lines on stdout
    out = tmp_path_factory.mktemp("montecarlo")
    stdout = run_cli(["batch-montecarlo", "--quick", "--out", str(out)], out).stdout
    assert "| residual |" in stdout and "| nominal |" in stdout
    return out, json.loads((out / "montecarlo.json").read_text())


def test_quick_mode_writes_its_outputs(quick):
    out, data = quick
    table = (out / "montecarlo.md").read_text()
    assert "| residual |" in table and "| nominal |" in table
    assert (out / "montecarlo.png").stat().st_size > 10_000
    assert data["n_batch"] == N_QUICK and data["steps"] == STEPS_QUICK
    for r in data["controllers"].values():
        assert all(len(v) == N_QUICK for v in r["per_instance"].values())
        assert np.array(r["theta_deg"]).shape == (N_QUICK, STEPS_QUICK + 1)
        assert r["wall_time_s"] > 0 and r["time_per_step_ms"] > 0


def test_rates_are_those_of_the_trajectories(quick):
    """Success and violations recomputed from the stored angle and tip trajectories."""
    _, data = quick
    window = int(round(1.0 / data["dt"]))
    for name, r in data["controllers"].items():
        theta, tip = np.array(r["theta_deg"]), np.array(r["tip"])
        success = np.all(np.abs(theta[:, -window:]) < study.SUCCESS_DEG, axis=1)
        violated = np.abs(tip) > study.TIP_LIMIT + 1e-9
        per = r["per_instance"]
        np.testing.assert_array_equal(per["success"], success, err_msg=name)
        np.testing.assert_array_equal(per["violation_steps"], violated.sum(axis=1),
                                      err_msg=name)
        assert r["success_rate"] == pytest.approx(success.mean(), abs=1e-15)
        assert r["violation_rate"] == pytest.approx(violated.any(axis=1).mean(), abs=1e-15)
        assert r["violation_step_rate"] == pytest.approx(violated.mean(), abs=1e-15)
        assert r["solver_failure_rate"] == pytest.approx(
            np.sum(per["solver_failures"]) / (N_QUICK * STEPS_QUICK), abs=1e-15)


def test_residual_model_improves_on_the_nominal_model(quick):
    _, data = quick
    nom, res = data["controllers"]["nominal"], data["controllers"]["residual"]
    # the README's claim, strictly: more stabilised, fewer instances and steps violated
    assert res["success_rate"] > nom["success_rate"], (res["success_rate"], nom["success_rate"])
    assert res["violation_rate"] < nom["violation_rate"]
    assert res["violation_step_rate"] < nom["violation_step_rate"]
    assert res["median_cost"] < nom["median_cost"]
    # and the comparison is one of the models, not of solver failures
    for r in (nom, res):
        assert r["solver_failure_rate"] <= 0.01, r["solver_failure_rate"]


def test_too_short_runs_are_refused():
    with pytest.raises(SystemExit):
        main(["batch-montecarlo", "--steps", "10", "--n-batch", "2"])
