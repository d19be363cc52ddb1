"""The batched Monte-Carlo example runs end to end in its quick mode (8 instances)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from _cli import run_cli


def test_batch_montecarlo_quick(tmp_path):
    # a subprocess, as a user runs it: exit status 0, no acados C lines on stdout
    out = run_cli(["batch-montecarlo", "--quick", "--out", str(tmp_path)], Path.cwd()).stdout
    assert "| residual |" in out and "| nominal |" in out
    data = json.loads((tmp_path / "montecarlo.json").read_text())
    assert (tmp_path / "montecarlo.png").stat().st_size > 10_000
    assert data["n_batch"] == 8 and data["steps"] == 25
    for r in data["controllers"].values():
        per = r["per_instance"]
        assert all(len(v) == 8 for v in per.values())
        for key in ("success_rate", "violation_rate", "solver_failure_rate"):
            assert 0.0 <= r[key] <= 1.0
        assert r["wall_time_s"] > 0 and r["time_per_step_ms"] > 0
        assert np.array(r["theta_deg"]).shape == (8, 26)
        # the reported rates are those of the per-instance outcomes
        assert r["success_rate"] == np.mean(per["success"])
        assert r["violation_rate"] == np.mean(per["violated"])
    # the residual corrects the wrong pole mass: not worse than the nominal model here
    c = data["controllers"]
    assert c["residual"]["success_rate"] >= c["nominal"]["success_rate"]
