"""benchmarks/bench_glue.py: time split and framework glue per stage vs the original loop.

Short run (N = 10, a few steps): asserts the structure of the result, the PNG next to the
JSON, and the one timing relation that holds with a wide margin even on a loaded machine
(ours spends far less glue per stage than the original per-stage loop, which makes ~9
ctypes calls per stage).
"""

from __future__ import annotations

import json

import pytest

from _bench import assert_png, load


@pytest.fixture(scope="module")
def bench_glue():
    return load("bench_glue")


def test_glue_split_and_json(bench_glue, tmp_path):
    assert bench_glue.main(["--horizons", "2", "10", "--steps", "30", "--warmup", "3",
                            "--out", str(tmp_path)]) == 0
    result = json.loads((tmp_path / "glue.json").read_text())
    # the figure next to the JSON (glue over N with the fits and the target line)
    assert_png(tmp_path / "glue.png")
    rows = {r["tool"]: r for r in result["rows"] if r["N"] == 10}
    assert set(rows) == {"ours-embedded", "ours-external", "ours-external-casadi",
                         "original-replica"}
    for r in rows.values():
        assert r["N"] == 10 and r["wall_us"] > 0 and r["model_us"] > 0
        assert r["max_trajectory_deviation"] <= 1e-6
    emb, ext, orig = rows["ours-embedded"], rows["ours-external"], rows["original-replica"]
    cas = rows["ours-external-casadi"]
    assert emb["nominal_us"] == 0 and ext["nominal_us"] > 0 and ext["acados_sim_us"] > 0
    assert cas["nominal_us"] > 0 and cas["acados_sim_us"] == 0  # one mapped CasADi call
    # the split adds up: model + parameters + nominal + acados <= wall time
    for r in (emb, ext, cas):
        parts = r["model_us"] + r["parameters_us"] + r["nominal_us"] + r["acados_ocp_us"]
        assert parts <= r["wall_us"] * 1.001
    assert emb["glue_per_stage_median_us"] < orig["glue_per_stage_median_us"] / 3
    # the fit glue(N) = a + b N goes through the two horizons' medians
    fits = result["fits"]
    assert set(fits) == set(rows) == set(result["fits_outside_model_call"])
    for tool, fit in fits.items():
        assert fit["horizons"] == [2, 10]
        g = {r["N"]: r["glue_beyond_raw_model_median_us"] for r in result["rows"]
             if r["tool"] == tool}
        assert fit["fixed_us"] + 10 * fit["per_stage_us"] == pytest.approx(g[10], abs=1e-6)
    # the original loop's cost per stage (~9 ctypes calls) is far above ours
    assert fits["ours-embedded"]["per_stage_us"] < fits["original-replica"]["per_stage_us"] / 3
