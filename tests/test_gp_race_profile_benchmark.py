"""benchmarks/bench_gp_race_profile.py on a short closed loop with ``--floor``: every row
(nominal, an exact and an online GP) is profiled, the floor table is the ratios it says
(per round, against that round's nominal step), and the figure is written next to the JSON.
Timings are not asserted (a loaded machine).

Runs the script in a process of its own, as users run it (torch after acados' libraries in
the test process can crash: see tests/test_batch_benchmark.py).
"""

from __future__ import annotations

import json

import pytest

from _bench import assert_png, run

pytest.importorskip("gpytorch")


def test_race_profile_floor_json_and_png(tmp_path):
    out = tmp_path / "race.json"
    proc = run("bench_gp_race_profile", "--steps", "12", "--rows", "exact:30", "online:20",
               "--floor", "--out", str(out), cwd=tmp_path)
    res = json.loads(out.read_text())
    assert list(res["rows"]) == ["nominal", "exact-30", "online-20"]
    for key, rounds in res["rows"].items():
        (m,) = rounds
        assert m["step_cpu"] > 0 and m["time_feedback"] > 0
        assert (m["gp_call"] > 0) == (key != "nominal")
        assert (m["online_update"] > 0) == (key == "online-20")
    nominal = res["rows"]["nominal"][0]["step_cpu"]
    assert set(res["floor"]) == {"exact-30", "online-20"}
    for key, (f,) in res["floor"].items():
        m = res["rows"][key][0]
        assert f["round"] == 0 and f["nominal"] == nominal
        assert f["actual_ratio"] == pytest.approx(m["actual_step"] / nominal)
        assert f["floor_ratio"] == pytest.approx(m["floor_step"] / nominal)
    png = out.with_suffix(".png")
    assert_png(png)
    assert f"plot: {png}" in proc.stdout
