"""benchmarks/bench_pytorch_jacobian.py on a tiny network: every (depth, batch, mode) row
is timed and written to the JSON, and the figure is written next to it (the same name,
``.png``); ``--no-plot`` writes none. Timings are not asserted (a loaded machine).

Runs the script in a process of its own, as users run it (torch after acados' libraries in
the test process can crash: see tests/test_batch_benchmark.py).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from _bench import assert_png, run

pytest.importorskip("torch")


def _run(out: Path, *extra: str):
    return run("bench_pytorch_jacobian", "--layers", "1", "2", "--batch", "2", "5", "--width",
               "8", "--warmup", "1", "--repeats", "2", "--out", str(out), *extra,
               cwd=out.parent)


def test_jacobian_rows_json_and_png(tmp_path):
    out = tmp_path / "results"
    proc = _run(out)
    (path,) = out.glob("bench_pytorch_jacobian-*.json")
    doc = json.loads(path.read_text())
    assert {(r["layers"], r["N"], r["mode"]) for r in doc["results"]} == {
        (L, n, m) for L in (1, 2) for n in (2, 5) for m in ("batched", "rev", "fwd", "compiled")}
    for r in doc["results"]:
        assert len(r["times_s"]) == 2 and 0 < r["best_s"] <= r["median_s"]
    assert doc["meta"]["width"] == 8 and doc["meta"]["repeats"] == 2
    png = path.with_suffix(".png")
    assert_png(png)
    assert f"wrote {path}" in proc.stdout and f"wrote {png}" in proc.stdout


def test_jacobian_no_plot(tmp_path):
    out = tmp_path / "results"
    _run(out, "--modes", "batched", "--no-plot")
    assert len(list(out.glob("*.json"))) == 1 and not list(out.glob("*.png"))
