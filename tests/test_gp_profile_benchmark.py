"""benchmarks/bench_gp_profile.py in its quick mode (D = 100 and 400): every part of the
call is profiled, the derived columns are the differences they are said to be, and the
figure is written next to the JSON; ``--no-plot`` writes none. Timings are not asserted.

Runs the script in a process of its own, as users run it (torch after acados' libraries in
the test process can crash: see tests/test_batch_benchmark.py).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from _bench import assert_png, run

pytest.importorskip("gpytorch")


def _run(out: Path, *extra: str):
    return run("bench_gp_profile", "--quick", "--out", str(out), *extra, cwd=out.parent)


def test_gp_profile_quick_json_and_png(tmp_path):
    out = tmp_path / "profile.json"
    proc = _run(out)
    res = json.loads(out.read_text())
    assert set(res["rows"]) == {"100", "400"}
    for b in res["rows"].values():
        assert set(b) == {"call", "checks", "fresh", "threads", "run", "blas", "exp",
                          "numpy_in_run", "layers"}
        assert min(b["call"], b["run"], b["blas"], b["exp"]) > 0
        assert b["numpy_in_run"] == pytest.approx(b["run"] - b["blas"] - b["exp"])
        assert b["layers"] == pytest.approx(b["call"] - b["run"])
    png = out.with_suffix(".png")
    assert_png(png)
    assert f"plot: {png}" in proc.stdout and "| 400 |" in proc.stdout


def test_gp_profile_no_plot(tmp_path):
    out = tmp_path / "profile.json"
    _run(out, "--no-plot")
    assert out.exists() and not out.with_suffix(".png").exists()
