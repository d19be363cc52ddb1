"""benchmarks/bench_batch.py in its quick mode: structure of the result, the split adds up,
batched and looped controllers give the same trajectories (1e-10), and the one timing
relation that holds with a wide margin even on a loaded machine (8 instances in one batch
beat 8 independent controllers: one model call instead of 8).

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
        if r["n_batch"] == 8:
            assert m["loop_s"] > m["batched_s"], r
        # the batch computes what the independent controllers compute
        assert r["max_abs_X_batch_minus_loop"] <= 1e-10, r
    assert result["targets"] and all(isinstance(t["pass"], bool) for t in result["targets"])
    for fixed in result["fixed_cost"].values():
        assert set(fixed["per_instance_us"]) == {"1", "8"}
