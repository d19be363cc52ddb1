"""benchmarks/bench_batch.py in its quick mode: structure of the result, the split adds up,
batched and looped controllers give the same trajectories (1e-10), the ratios are the
ones of the measured times, and every speed claim comes as a PASS/MISS target (judged by
the benchmark, not here: timings depend on the machine's load; e.g. "8 instances in one
batch beat 8 independent controllers").

Runs the script in a process of its own, as users run it. (In the test process torch would
be called after acados' libraries were loaded with RTLD_GLOBAL, and the PyPI build's
libqpOASES_e exports a naive ``dgemm_``/``sgemm_`` that torch's first matrix product then
binds to: a segfault. Reported to the lead, l4acados._acados.)
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_batch.py"


def test_bench_batch_quick(tmp_path):
    out = tmp_path / "bench_batch.json"
    proc = subprocess.run([sys.executable, str(BENCH), "--quick", "--rounds", "4", "--out",
                           str(out)], capture_output=True, text=True, env=dict(os.environ),
                          cwd=tmp_path, timeout=900)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "targets:" in proc.stdout
    result = json.loads(out.read_text())
    assert out.with_suffix(".png").stat().st_size > 10_000
    models = {r["model"] for r in result["rows"]}
    assert models == {"mlp64x2", "mlp512x1", "gp_exact_D100_cov"}
    for r in result["rows"]:
        assert r["N"] == 20 and r["n_batch"] in (1, 8)
        m = r["min"]
        assert 0 < m["acados_s"] and 0 < m["model_s"] and 0 < m["batched_s"]
        split = r["split_in_batched_s"]
        assert split["model"] > 0 and split["acados"] > 0 and split["ours"] >= 0
        # the ratios the targets are judged on are those of the measured minima
        assert r["loop_over_batched_min"] == pytest.approx(m["loop_s"] / m["batched_s"])
        assert r["batched_over_floor_min"] == pytest.approx(
            m["batched_s"] / (m["acados_s"] + m["model_s"]))
        if r["n_batch"] == 1:
            assert r["batched_over_single_min"] == pytest.approx(m["batched_s"] / m["single_s"])
        # the batch computes what the independent controllers compute
        assert r["max_abs_X_batch_minus_loop"] <= 1e-10, r
    targets = result["targets"]
    assert targets and all(isinstance(t["pass"], bool) for t in targets)
    # one target per claim and row: batched vs floor, n=1 vs single, n=8 vs the loop of 8
    texts = [t["text"] for t in targets]
    for r in result["rows"]:
        tag = f"{r['model']} {r['config']} n={r['n_batch']}:"
        assert sum(t.startswith(tag) for t in texts) == 2, (tag, texts)
        if r["n_batch"] == 8:
            assert any(t.startswith(f"{tag} faster than 8 ResidualLearningMPCs") for t in texts)
    for t in targets:
        assert ("PASS  " if t["pass"] else "MISS  ") + t["text"] in proc.stdout
    for fixed in result["fixed_cost"].values():
        assert set(fixed["per_instance_us"]) == {"1", "8"}
