"""The lane-change study's pieces that need no simulation: the task list and the table
over excitation seeds (the quick run of test_lane_change.py goes through the runner)."""

from __future__ import annotations

import pytest

from l4acados.examples.lane_change.tasks import seed_table, study_tasks


def _kw(**over):
    kw = {"quick": True, "features": ("paper",), "datasets": ("excited", "plain"),
          "seeds": (0, 1, 2), "excitation": 0.05, "n_points": 136, "probability": 0.95,
          "gp_iterations": 200, "min_noise": 1e-6, "exact_reference": None, "threads": 1}
    return {**kw, **over}


def test_one_task_for_the_seed_free_runs_and_one_per_seed():
    tasks = study_tasks(**_kw())
    assert [t.id for t in tasks] == ["base", "excited/seed0", "excited/seed1",
                                     "excited/seed2"]
    assert tasks[0].settings["experiment"]["datasets"] == ["plain"]
    assert tasks[2].settings["seeds"] == [1]
    assert tasks[2].settings["experiment"]["exact_reference"] is False
    assert [t.id for t in study_tasks(**_kw(datasets=("plain",)))] == ["base"]


def test_seed_table_gives_mean_std_ci_and_violation_rate():
    def m(rms, viol):
        return {"lateral_error_rms_m": rms, "lateral_error_max_m": 2 * rms,
                "jerk_rms_m_s3": 0.1, "time_mean_ms": 3.0, "completed": True,
                "solver_failures": 0, "violations": {"count": viol, "cycles": 100,
                                                     "rate": viol / 100}}

    runs = {"zo": {"0": m(0.1, 0), "1": m(0.2, 2), "2": m(0.3, 1)}}
    md, numbers = seed_table(runs, 3, 0.95)
    row = md.splitlines()[2]
    assert row.startswith("| zo | 3/3 | 3/3 | 0 | 0.200 ± 0.100 [")
    assert row.endswith("| 1.0 ± 1.0 [0.0, 3.5] | 5.0 |")
    assert numbers["zo"]["violation_rate"]["mean"] == pytest.approx(0.01)
    assert numbers["zo"]["violation_target"] == pytest.approx(0.05)
