"""The NN benchmark (paper, Fig. 2): quick grid, trajectory agreement, targets, outputs.

One quick run (N = 10, L = 1, CPU-T1, a few closed-loop steps) is shared by the module.
Without ``l4casadi`` installed the run leaves the L4CasADi tool out and the L4CasADi test
is skipped with the install command as the reason; everything else still runs.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from l4acados.examples.nn_benchmark import benchmark  # noqa: E402
from l4acados.examples.nn_benchmark.original_paper import (  # noqa: E402
    original_paper_available,
)
from l4acados.examples.nn_benchmark.problem import (  # noqa: E402
    DoubleIntegratorProblem,
    ZeroMLP,
)
from l4acados.examples.nn_benchmark.targets import (  # noqa: E402
    PAPER_SPEEDUPS,
    TARGETS,
    evaluate_targets,
    paper_speedup,
)
from l4acados.examples.nn_benchmark.tools import (  # noqa: E402
    LoopResult,
    OriginalTool,
    OursTool,
    TrajectoryMismatchError,
    check_trajectories,
    l4casadi_available,
    run_closed_loops,
)
from l4acados.models import CallableResidualModel  # noqa: E402

L4CASADI_MISSING = l4casadi_available()
ORIGINAL_PAPER_MISSING = original_paper_available()
N_TEST = 10


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("nn_benchmark")
    tools = [t for t in benchmark.ALL_TOOLS if t != "l4casadi" or L4CASADI_MISSING is None]
    tools += ["ours-vmap", "ours-eager"]  # share the ours-embedded solver: no extra build
    argv = ["--quick", "--horizons", str(N_TEST), "--steps", "12", "--warmup", "3",
            "--floor-repeats", "3", "--no-progress", "--no-cuda", "--out", str(out),
            "--tools", *tools]
    # a subprocess, as a user runs it: exit status 0, no acados C lines on stdout
    from _cli import run_cli

    proc = run_cli(["bench", "nn", *argv], tmp_path_factory.mktemp("cwd"))
    assert "| L | N |" in proc.stdout  # the table
    return out, json.loads((out / "results.json").read_text())


def test_zero_mlp_is_zero_and_sized():
    net = ZeroMLP(3)
    linear = [m for m in net if isinstance(m, torch.nn.Linear)]
    assert len(linear) == 3 + 2 and all(m.out_features == 512 for m in linear[:-1])
    x = torch.randn(7, 2)
    assert torch.all(net(x) == 0)
    assert not any(p.requires_grad for p in net.parameters())


def test_paper_speedups_interpolate_between_anchors():
    for (N, L), s in PAPER_SPEEDUPS.items():
        assert paper_speedup(N, L) == pytest.approx(s)
    assert PAPER_SPEEDUPS[(10, 1)] < paper_speedup(30, 1) < PAPER_SPEEDUPS[(100, 1)]
    assert paper_speedup(216, 20) == pytest.approx(30.0)
    assert PAPER_SPEEDUPS[(10, 1)] < paper_speedup(10, 10) < PAPER_SPEEDUPS[(10, 20)]
    with pytest.raises(ValueError, match="N >= 10"):
        paper_speedup(5, 1)


def test_targets_pass_and_miss_with_margin():
    times = {("ours-embedded", 10, 1): 1.0, ("l4casadi", 10, 1): 2.0,
             ("original-paper", 10, 1): 4.0, ("original-replica", 10, 1): 9.0,
             ("ours-embedded", 1, 1): 1.0, ("l4casadi", 1, 1): 1.5,
             ("ours-embedded", 100, 1): 1.0, ("original-paper", 100, 1): 2.9}
    tg = {t.name: t for t in evaluate_targets(times, {(100, 1): 0.7})}
    miss = next(t for n, t in tg.items() if "L4CasADi, N=10" in n)
    assert not miss.passed and miss.shortfall == pytest.approx(1 - 2.0 / 3.5)
    assert "MISS" in miss.line() and "43%" in miss.line()
    assert next(t for n, t in tg.items() if "L4CasADi, N=1," in n).passed
    assert next(t for n, t in tg.items() if "original code, N=10" in n).passed  # 4 >= 1.5
    assert not next(t for n, t in tg.items() if "original code, N=100" in n).passed  # 2.9 < 3
    assert not any("replica" in n for n in tg)  # the replica gets no target
    floor = next(t for n, t in tg.items() if "floor" in n)
    assert floor.required == 1.3 and not floor.passed  # 1.0 / 0.7 = 1.43 > 1.3
    assert set(TARGETS) >= {("l4casadi", 1, 20), ("l4casadi", 100, 20),
                            ("original-paper", 100, 1)}


def test_block_interleaving_gives_the_same_loops():
    problem = DoubleIntegratorProblem(N=5)

    def model():
        return CallableResidualModel(lambda z: 0.1 * np.sin(z[:, :1]),
                                     lambda z: np.stack([0.1 * np.cos(z[:, :1]),
                                                         np.zeros((len(z), 1)),
                                                         np.zeros((len(z), 1))], axis=2))

    tools = [OriginalTool(problem, model()), OursTool(problem, model(), "embedded")]
    a = run_closed_loops(tools, problem, steps=7, warmup=2)
    b = run_closed_loops(tools, problem, steps=7, warmup=2, block=4)
    for name in a:
        np.testing.assert_array_equal(a[name].X, b[name].X)
        np.testing.assert_array_equal(a[name].U, b[name].U)
    check_trajectories(b, where="block")
    with pytest.raises(ValueError, match="block"):
        run_closed_loops(tools, problem, steps=1, warmup=0, block=0)


def test_trajectory_mismatch_raises_on_synthetic_loops():
    X = np.zeros((4, 2))
    U = np.zeros((3, 1))
    a = LoopResult("a", np.zeros(3), X, U, 0)
    b = LoopResult("b", np.zeros(3), X + 1e-9, U, 0)
    assert check_trajectories({"a": a, "b": b}) == pytest.approx(1e-9)
    c = LoopResult("c", np.zeros(3), X, U + 1e-3, 0)
    with pytest.raises(TrajectoryMismatchError, match="disagree"):
        check_trajectories({"a": a, "c": c}, where="test")


def test_quick_run_outputs_and_agreement(quick_run):
    out, res = quick_run
    assert {p.name for p in out.iterdir()} >= {"results.json", "table.md", "fig2.png"}
    assert (out / "fig2.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    tools = {r["tool"] for r in res["records"]}
    assert {"original-replica", "ours-embedded", "ours-external", "ours-vmap",
            "ours-eager"} <= tools
    assert ("original-paper" in tools) == (ORIGINAL_PAPER_MISSING is None)
    if ORIGINAL_PAPER_MISSING is not None:  # says why, instead of a silent gap
        assert "original-paper" in res["skipped"]
    for r in res["records"]:
        assert r["N"] == N_TEST and r["L"] == 1 and r["config"] == "CPU-T1"
        assert len(r["times_ms"]) == 12 and r["mean_ms"] > 0
    for c in res["trajectory_checks"]:
        assert c["max_deviation"] <= 1e-6
    overs = {(s["ours"], s["over"]) for s in res["speedups"]}
    assert ("ours-embedded", "original-replica") in overs
    floors = [f for f in res["floors"] if f["tool"] == "ours-embedded"]
    assert floors and floors[0]["floor_ms"] > floors[0]["model_ms"] > 0
    assert "CPU-T1" in (out / "table.md").read_text()


def test_quick_run_l4casadi(quick_run):
    if L4CASADI_MISSING is not None:
        pytest.skip(L4CASADI_MISSING)
    _, res = quick_run
    rec = [r for r in res["records"] if r["tool"] == "l4casadi"]
    assert rec and rec[0]["mean_ms"] > 0
    assert "l4casadi" in res["trajectory_checks"][0]["tools"]
    assert any(t["name"].startswith("ours-embedded vs L4CasADi") for t in res["targets"]["CPU-T1"])


def test_different_problems_fail_loudly(quick_run):
    """A tool with a non-zero residual solves another problem: the check must raise."""
    problem = DoubleIntegratorProblem(N=N_TEST)
    zero = CallableResidualModel(lambda z: np.zeros((z.shape[0], 1)),
                                 lambda z: np.zeros((z.shape[0], 1, 3)))
    shifted = CallableResidualModel(lambda z: np.full((z.shape[0], 1), 0.5),
                                    lambda z: np.zeros((z.shape[0], 1, 3)))
    tools = [OriginalTool(problem, zero), OursTool(problem, shifted, "embedded")]
    res = run_closed_loops(tools, problem, steps=4, warmup=0)
    with pytest.raises(TrajectoryMismatchError, match="do not solve the same problem"):
        check_trajectories(res, where="test")


def test_quick_run_original_paper(quick_run):
    """The paper's own code (Cython) runs next to ours when acados >= 0.4 is in use, on the
    same problem (its closed loop agrees with ours to --atol)."""
    if ORIGINAL_PAPER_MISSING is not None:
        pytest.skip(ORIGINAL_PAPER_MISSING)
    _, res = quick_run
    rec = [r for r in res["records"] if r["tool"] == "original-paper"]
    assert rec and rec[0]["median_ms"] > 0
    assert "original-paper" in res["trajectory_checks"][0]["tools"]
    assert any("original code" in t["name"] for t in res["targets"]["CPU-T1"])


def test_original_paper_unavailable_says_why(tmp_path):
    reason = original_paper_available(tmp_path)
    assert reason is not None and "l4acados_original" in reason


def test_random_weights_are_fixed_and_nonzero():
    a, b = ZeroMLP(2, 16, weights="random"), ZeroMLP(2, 16, weights="random")
    x = torch.randn(5, 2)
    assert torch.equal(a(x), b(x)) and torch.any(a(x) != 0)
    with pytest.raises(ValueError, match="weights"):
        ZeroMLP(1, weights="ones")


def test_restatistic_from_saved_json(quick_run, tmp_path):
    out, res = quick_run
    assert benchmark.main(["--from-json", str(out / "results.json"), "--statistic", "min",
                           "--out", str(tmp_path)]) == 0
    again = json.loads((tmp_path / "results.json").read_text())
    assert again["records"] == res["records"] and again["meta"]["statistic_key"] == "min_ms"
    t = {(r["tool"], r["N"], r["L"]): r["min_ms"] for r in res["records"]}
    for s in again["speedups"]:
        expected = t[(s["over"], s["N"], s["L"])] / t[(s["ours"], s["N"], s["L"])]
        assert s["speedup"] == pytest.approx(expected)
    assert "min ms per RTI iteration" in (tmp_path / "table.md").read_text()
