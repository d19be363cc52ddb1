"""benchmarks/bench_hessian.py in its quick mode (issue 19): the result's structure, every
row solved with EXACT, and the claim that holds with a wide margin: with the learned
curvature (EXACT) SQP needs fewer iterations than GAUSS_NEWTON on the learned terminal
value with the analytic model (GAUSS_NEWTON does not converge in 100 iterations there).

Runs the script in a process of its own, as users run it (torch after acados' libraries in
the test process can crash: see tests/test_batch_benchmark.py).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_hessian.py"


def test_bench_hessian_quick(tmp_path):
    out = tmp_path / "bench_hessian.json"
    proc = subprocess.run([sys.executable, str(BENCH), "--quick", "--out", str(out)],
                          capture_output=True, text=True, env=dict(os.environ), cwd=tmp_path,
                          timeout=900)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "targets:" in proc.stdout
    assert out.with_suffix(".png").stat().st_size > 10_000
    result = json.loads(out.read_text())
    rows = result["rows"]
    keys = {(r["case"], r["model"], r["hessian_approx"]) for r in rows}
    assert keys == {(c, m, h) for c in ("terminal_value", "dynamics")
                    for m in ("callable", "pytorch", "jax", "gp")
                    for h in ("GAUSS_NEWTON", "EXACT")}
    for r in rows:
        assert r["time_s"] > 0 and r["sqp_iter"] >= 1
    by = {(r["case"], r["model"], r["hessian_approx"]): r for r in rows}
    for case in ("terminal_value", "dynamics"):  # the analytic model: the same function
        ex, gn = by[(case, "callable", "EXACT")], by[(case, "callable", "GAUSS_NEWTON")]
        assert ex["status"] == 0
        assert ex["sqp_iter"] < gn["sqp_iter"] or gn["status"] != 0
    assert by[("terminal_value", "jax", "EXACT")]["sqp_iter"] == \
        by[("terminal_value", "callable", "EXACT")]["sqp_iter"]  # jax.hessian, same function
    d = result["design"]
    assert d["taylor_pack_s"] > 0 and d["contracted_read_and_pack_s"] > 0
    assert sorted(os.listdir(tmp_path)) == ["bench_hessian.json", "bench_hessian.png"]
