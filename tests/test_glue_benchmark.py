"""benchmarks/bench_glue.py: time split and framework glue per stage vs the original loop.

Short run (N = 10, a few steps): asserts the structure of the result and the one timing
relation that holds with a wide margin even on a loaded machine (ours spends far less glue
per stage than the original per-stage loop, which makes ~9 ctypes calls per stage).
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_glue.py"


@pytest.fixture(scope="module")
def bench_glue():
    spec = importlib.util.spec_from_file_location("bench_glue", BENCH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_glue_split_and_json(bench_glue, tmp_path):
    assert bench_glue.main(["--horizons", "10", "--steps", "30", "--warmup", "3",
                            "--out", str(tmp_path)]) == 0
    result = json.loads((tmp_path / "glue.json").read_text())
    rows = {r["tool"]: r for r in result["rows"]}
    assert set(rows) == {"ours-embedded", "ours-external", "ours-external-casadi", "original"}
    for r in rows.values():
        assert r["N"] == 10 and r["wall_us"] > 0 and r["model_us"] > 0
        assert r["max_trajectory_deviation"] <= 1e-6
    emb, ext, orig = rows["ours-embedded"], rows["ours-external"], rows["original"]
    cas = rows["ours-external-casadi"]
    assert emb["nominal_us"] == 0 and ext["nominal_us"] > 0 and ext["acados_sim_us"] > 0
    assert cas["nominal_us"] > 0 and cas["acados_sim_us"] == 0  # one mapped CasADi call
    # the split adds up: model + parameters + nominal + acados <= wall time
    for r in (emb, ext, cas):
        parts = r["model_us"] + r["parameters_us"] + r["nominal_us"] + r["acados_ocp_us"]
        assert parts <= r["wall_us"] * 1.001
    assert emb["glue_per_stage_median_us"] < orig["glue_per_stage_median_us"] / 3
