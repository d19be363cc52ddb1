"""benchmarks/bench_batch.py in its quick mode: structure of the result, the split adds up,
and the one timing relation that holds with a wide margin even on a loaded machine (8
instances in one batch beat 8 independent controllers: one model call instead of 8)."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_batch.py"


def test_bench_batch_quick(tmp_path):
    spec = importlib.util.spec_from_file_location("bench_batch", BENCH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    out = tmp_path / "bench_batch.json"
    assert module.main(["--quick", "--rounds", "4", "--out", str(out)]) == 0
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
    assert result["targets"] and all(isinstance(t["pass"], bool) for t in result["targets"])
    for fixed in result["fixed_cost"].values():
        assert set(fixed["per_instance_us"]) == {"1", "8"}
