"""benchmarks/bench_zogpmpc.py in its quick mode at one horizon: the JSON's row, the
markdown table with its PASS/MISS verdicts, and the figure next to them (timings are not
asserted: a loaded machine makes them noisy; the benchmark judges its targets itself)."""

from __future__ import annotations

import json

import pytest

from _bench import assert_png, load


@pytest.fixture(scope="module")
def bench_zogpmpc():
    return load("bench_zogpmpc")


def test_zogpmpc_quick_json_md_png(bench_zogpmpc, tmp_path, capsys):
    assert bench_zogpmpc.main(["--quick", "--horizons", "10", "--out", str(tmp_path)]) == 0
    doc = json.loads((tmp_path / "bench_zogpmpc.json").read_text())
    assert doc["quick"] is True
    (row,) = doc["rows"]
    assert (row["N"], row["nx"], row["nu"], row["nd"], row["steps"]) == (10, 9, 3, 3, 30)
    assert min(row["c_us"], row["numpy_us"], row["numpy_math_only_us"],
               row["iteration_c_us"], row["qp_us"]) > 0
    assert row["ratio"] == pytest.approx(row["numpy_us"] / row["c_us"])
    assert row["share_c"] == pytest.approx(row["c_us"] / row["iteration_c_us"])
    assert row["pass_ratio"] == (row["ratio"] >= 10.0)
    assert row["pass_share"] == (row["share_c"] <= 0.05)
    md = (tmp_path / "bench_zogpmpc.md").read_text()
    verdicts = ("PASS" if row["pass_ratio"] else "MISS", "PASS" if row["pass_share"] else "MISS")
    assert md.splitlines()[-1].endswith(f"| {verdicts[0]} | {verdicts[1]} |")
    png = tmp_path / "bench_zogpmpc.png"
    assert_png(png)
    assert f"wrote {png}" in capsys.readouterr().out


def test_zogpmpc_no_plot(bench_zogpmpc, tmp_path):
    assert bench_zogpmpc.main(["--quick", "--horizons", "10", "--no-plot",
                               "--out", str(tmp_path)]) == 0
    assert (tmp_path / "bench_zogpmpc.json").exists()
    assert not (tmp_path / "bench_zogpmpc.png").exists()
