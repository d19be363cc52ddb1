"""benchmarks/bench_pytorch_overhead.py: structure of a tiny run, the timed calls
reproduce the module's value and Jacobian, the PNG next to the JSON (none with
``--no-plot``); timings are not asserted: a loaded machine makes them noisy, the benchmark
prints PASS/MISS itself."""

from __future__ import annotations

import json

import pytest

from _bench import assert_png, load

pytest.importorskip("torch")


def test_overhead_rows_and_json(tmp_path, capsys):
    module = load("bench_pytorch_overhead")
    assert module.main(["--layers", "1", "--batch", "1", "3", "--repeats", "5",
                        "--out", str(tmp_path)]) == 0
    rows = json.loads((tmp_path / "overhead.json").read_text())["rows"]
    # the figure next to the JSON (times and overheads per batch size, target line)
    assert_png(tmp_path / "overhead.png")
    assert [(r["L"], r["N"]) for r in rows] == [(1, 1), (1, 3)]
    for r in rows:
        assert min(r["raw_us"], r["graph_us"], r["evaluate_us"], r["eager_us"]) > 0
        assert r["overhead_vs_graph_us"] == pytest.approx(r["evaluate_us"] - r["graph_us"])
        # what was timed computes the module's value and Jacobian (float32 network)
        assert set(r["check"]) == {"raw", "evaluate", "eager"}
        for what, err in r["check"].items():
            assert err["value"] <= 1e-6 and err["jacobian"] <= 1e-6, (what, err)
    out = capsys.readouterr().out
    assert "evaluate - raw, L=1, N=3" in out and ("[PASS]" in out or "[MISS]" in out)


def test_overhead_no_plot(tmp_path):
    module = load("bench_pytorch_overhead")
    assert module.main(["--layers", "1", "--batch", "2", "--repeats", "3", "--no-plot",
                        "--out", str(tmp_path)]) == 0
    assert (tmp_path / "overhead.json").exists() and not (tmp_path / "overhead.png").exists()
