"""The study runner: same results serially, on worker processes and on a local Ray; failures
(an exception, a killed worker) recorded while the others finish; ``resume`` after an
interruption runs only what is left."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import _study_tasks as T
import numpy as np
import pytest

from l4acados.errors import OptionalDependencyError, StudyError
from l4acados.study import (
    RESULTS_FILE,
    Task,
    from_jsonable,
    load_records,
    run_tasks,
    summarize,
    task_seed,
    to_jsonable,
)

HERE = Path(__file__).resolve().parent


def _study() -> list[Task]:
    tasks = [Task(f"mc/seed{s}", T.noisy_mean, {"seed": s, "mu": 1.0}) for s in range(5)]
    tasks.append(Task("sum", T.noisy_mean, {"seed": 99, "mu": 0.0},
                      deps=("mc/seed0", "mc/seed3")))
    return tasks


def _lines(out: Path) -> list[dict]:
    return [json.loads(v) for v in (out / RESULTS_FILE).read_text().splitlines()]


@pytest.fixture(scope="module")
def serial_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("serial")
    return out, run_tasks(_study(), out=out, progress=False)


def test_serial_run_records_every_task_at_once(serial_run):
    out, run = serial_run
    assert run.summary() == "6 tasks: 6 finished, 0 failed"
    lines = _lines(out)
    # tasks that others depend on first, then the list's order; the dependent one last
    assert [d["id"] for d in lines] == ["mc/seed0", "mc/seed3", "mc/seed1", "mc/seed2",
                                        "mc/seed4", "sum"]
    res = run.results()
    # the dependent task saw its inputs
    assert res["sum"]["inputs"] == ["mc/seed0", "mc/seed3"]
    assert res["sum"]["from_deps"] == res["mc/seed0"]["mean"] + res["mc/seed3"]["mean"]
    # the result is the seeded computation, nothing else
    x = np.random.default_rng(2).normal(1.0, 1.0, size=200)
    assert res["mc/seed2"]["mean"] == float(x.mean())
    assert {d["status"] for d in lines} == {"ok"} and all(d["pid"] == os.getpid()
                                                          for d in lines)
    log = (out / "study.log").read_text().splitlines()
    assert sum("finished in" in v for v in log) == 6 and "[5/6] mc/seed4" in log[4]


def test_local_workers_give_identical_results(serial_run, tmp_path):
    run = run_tasks(_study(), out=tmp_path, workers=2, progress=False)
    assert run.results() == serial_run[1].results()
    pids = {d["pid"] for d in _lines(tmp_path)}
    assert os.getpid() not in pids  # they ran in the workers


def test_local_ray_gives_identical_results_and_records_failures(serial_run, tmp_path):
    pytest.importorskip("ray")
    tasks = _study() + [Task("boom", T.maybe_fail, {"action": "raise", "i": 1}),
                        Task("killed", T.maybe_fail, {"action": "kill", "i": 2}),
                        Task("after-killed", T.noisy_mean, {"seed": 1, "mu": 0.0},
                             deps=("killed",))]
    run = run_tasks(tasks, out=tmp_path, ray="local", workers=2, progress=False)
    assert run.backend == "ray"
    ok = {k: v for k, v in run.results().items()}
    assert ok == serial_run[1].results()
    rec = run.records
    assert "ValueError: task 1 raises on purpose" in rec["boom"].error
    assert not rec["killed"].ok and "died" in rec["killed"].error.lower()
    assert "not run" in rec["after-killed"].error
    assert run.summary().endswith("3 failed")
    import ray

    assert not ray.is_initialized()  # the local Ray of the run is shut down


def test_exception_and_killed_worker_are_recorded_while_the_others_finish(tmp_path):
    log = tmp_path / "ran.txt"
    tasks = [Task(f"t{i}", T.maybe_fail, {"action": "ok", "i": i, "log": str(log)})
             for i in range(6)]
    tasks[1] = Task("t1", T.maybe_fail, {"action": "raise", "i": 1})
    tasks[3] = Task("t3", T.maybe_fail, {"action": "kill", "i": 3})
    run = run_tasks(tasks, out=tmp_path, workers=2, progress=False)
    rec = run.records
    assert [k for k, r in rec.items() if r.ok] == ["t0", "t2", "t4", "t5"]
    assert rec["t1"].error == "ValueError: task 1 raises on purpose"
    assert "Traceback" in rec["t1"].traceback
    assert "died" in rec["t3"].error
    assert [rec[f"t{i}"].result["square"] for i in (0, 2, 4, 5)] == [0, 4, 16, 25]
    # the tasks in flight with the killed one were run again, not lost
    assert {int(v.split()[0]) for v in log.read_text().splitlines()} == {0, 2, 4, 5}
    assert run.summary() == "6 tasks: 4 finished, 2 failed"
    assert {d["id"]: d["status"] for d in _lines(tmp_path)}["t3"] == "failed"


def test_a_task_submitted_after_a_worker_died_is_run_in_a_new_pool():
    """The pool broke (a worker was killed) before the runner waited on it: submitting the
    next task must not raise BrokenProcessPool; the dead task is recorded, the next one
    runs in a new pool (the race behind a flaky failure of the test above under load)."""
    import concurrent.futures as cf

    from l4acados.study.backends import ProcessBackend

    backend = ProcessBackend(2)  # a free slot: the next task is submitted at once
    try:
        backend.submit("killed", (T.maybe_fail, {"action": "kill", "i": 0}, {}))
        cf.wait(list(backend._running))  # the pool knows its worker died; nobody waited yet
        backend.submit("next", (T.maybe_fail, {"action": "ok", "i": 3}, {}))
        first = dict(backend.wait())
        assert first["killed"]["status"] == "failed" and "died" in first["killed"]["error"]
        assert dict(backend.wait())["next"]["result"] == {"i": 3, "square": 9}
        assert backend.pending() == 0
    finally:
        backend.close()


def test_resume_after_an_interruption_runs_the_remaining_tasks_only(tmp_path):
    """A serial study whose process is killed at its fourth task, then resumed."""
    out, marker, log = tmp_path / "out", tmp_path / "marker", tmp_path / "ran.txt"
    script = textwrap.dedent(f"""
        import sys
        sys.path.insert(0, {str(HERE)!r})
        import _study_tasks as T
        from l4acados.study import Task, run_tasks
        action = ["ok", "ok", "ok", "kill-once", "ok", "ok"]
        tasks = [Task(f"t{{i}}", T.maybe_fail, {{"action": a, "i": i, "log": {str(log)!r},
                                                  "marker": {str(marker)!r}}})
                 for i, a in enumerate(action)]
        run = run_tasks(tasks, out={str(out)!r}, resume="--resume" in sys.argv,
                        progress=False)
        print(run.summary())
    """)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    first = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True,
                           text=True, timeout=120)
    assert first.returncode == -9  # killed in the middle of the study
    assert [d["id"] for d in _lines(out)] == ["t0", "t1", "t2"]
    marker.touch()
    second = subprocess.run([sys.executable, "-c", script, "--resume"], env=env,
                            capture_output=True, text=True, timeout=120)
    assert second.returncode == 0, second.stderr
    assert "6 tasks: 6 finished (3 from an earlier run), 0 failed" in second.stdout
    ran = [int(v.split()[0]) for v in log.read_text().splitlines()]
    assert ran == [0, 1, 2, 3, 4, 5]  # every task ran exactly once over both runs
    recs = load_records(out)
    assert [recs[f"t{i}"].result["square"] for i in range(6)] == [0, 1, 4, 9, 16, 25]


def test_resume_reruns_failed_tasks_and_checks_settings(tmp_path):
    tasks = [Task("a", T.maybe_fail, {"action": "raise", "i": 1}),
             Task("b", T.maybe_fail, {"action": "ok", "i": 2})]
    assert run_tasks(tasks, out=tmp_path, progress=False).summary().endswith("1 failed")
    with pytest.raises(StudyError, match="other settings"):
        run_tasks([Task("a", T.maybe_fail, {"action": "ok", "i": 5})], out=tmp_path,
                  resume=True, progress=False)
    # a failed task's settings are those of the new request: the retry replaces it
    fixed = [Task("a", T.maybe_fail, {"action": "raise", "i": 1}), tasks[1]]
    run = run_tasks(fixed, out=tmp_path, resume=True, progress=False)
    assert run.resumed == 1 and run.records["b"].resumed and not run.records["a"].resumed
    # without resume an earlier file is kept aside, not overwritten
    run_tasks(tasks[1:], out=tmp_path, progress=False)
    assert len(list(tmp_path.glob("tasks.*.jsonl"))) == 1
    assert [d["id"] for d in _lines(tmp_path)] == ["b"]


def test_bad_task_lists_are_rejected_before_anything_runs(tmp_path):
    t = Task("x", T.noisy_mean, {"seed": 0, "mu": 0.0})
    with pytest.raises(StudyError, match="unique"):
        run_tasks([t, t], progress=False)
    with pytest.raises(StudyError, match="not in the study"):
        run_tasks([Task("y", T.noisy_mean, {}, deps=("z",))], progress=False)
    with pytest.raises(StudyError, match="cycles"):
        run_tasks([Task("p", T.noisy_mean, {}, deps=("q",)),
                   Task("q", T.noisy_mean, {}, deps=("p",))], progress=False)
    with pytest.raises(StudyError, match="JSON-serialisable"):
        run_tasks([Task("s", T.noisy_mean, {"seed": object()})], progress=False)
    with pytest.raises(StudyError, match="resume"):
        run_tasks([t], resume=True, progress=False)
    assert not list(tmp_path.iterdir())


@pytest.fixture
def without_ray(monkeypatch):
    """``import ray`` fails inside the test, as where ray is not installed."""
    import builtins

    real = builtins.__import__

    def no_ray(name, *args, **kwargs):
        if name == "ray":
            raise ImportError("No module named 'ray'")
        return real(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_ray)


def test_without_ray_the_error_says_what_to_install(without_ray):
    with pytest.raises(OptionalDependencyError, match=r"l4acados\[ray\]"):
        run_tasks([Task("x", T.noisy_mean, {"seed": 0, "mu": 0.0})], ray="local",
                  progress=False)


def test_task_seed_is_a_function_of_the_id():
    assert task_seed("row/a") == task_seed("row/a")
    assert task_seed("row/a") != task_seed("row/b") != task_seed("row/b", base=1)
    assert 0 <= task_seed("x") < 2**63


def test_json_round_trip_of_arrays_is_exact():
    rng = np.random.default_rng(0)
    obj = {"a": rng.normal(size=(3, 2)), "i": np.arange(4, dtype=np.int32),
           "nan": np.array([np.nan, np.inf]), "t": (1, 2.5)}
    back = from_jsonable(json.loads(json.dumps(to_jsonable(obj))))
    np.testing.assert_array_equal(back["a"], obj["a"])
    assert back["i"].dtype == np.int32 and back["nan"][1] == np.inf
    assert np.isnan(back["nan"][0]) and back["t"] == [1, 2.5]


def test_summary_confidence_interval():
    s = summarize([1.0, 2.0, 3.0, 4.0])
    assert s.mean == 2.5 and s.std == pytest.approx(np.std([1, 2, 3, 4], ddof=1))
    half = 3.182446305284263 * s.std / 2  # t_{3, 0.975}
    assert (s.ci_low, s.ci_high) == pytest.approx((2.5 - half, 2.5 + half))
    assert summarize([7.0]).format() == "7.00" and summarize([7.0]).ci_low is None
    assert summarize([1.0, 3.0]).format(1, ci=False) == "2.0 ± 1.4"
    rate = summarize([0.0, 0.01, 0.0], bounds=(0.0, 1.0))
    assert rate.ci_low == 0.0 and rate.ci_high > rate.mean


def test_calibration_known_values():
    """z = (-2, -1, 0, 1, 3): mean 0.2, sample std sqrt(14.8 / 4), rms sqrt(3); inside
    |z| <= 1.96: 3 of 5, inside |z| <= 2.576: 4 of 5 (-2 is inside the second only, 3
    inside neither); non-finite scores left out; z-scores from y, mean and variance."""
    from l4acados.study.stats import calibration, z_scores

    c = calibration(np.array([-2.0, -1.0, 0.0, 1.0, 3.0, np.nan, np.inf]))
    assert c["n"] == 5 and c["n_nonfinite"] == 2 and c["mean"] == pytest.approx(0.2)
    assert c["std"] == pytest.approx(np.sqrt(14.8 / 4)) and c["rms"] == pytest.approx(np.sqrt(3))
    assert c["coverage"] == pytest.approx({"95": 0.6, "99": 0.8})
    assert c["coverage_se"]["95"] == pytest.approx(np.sqrt(0.95 * 0.05 / 5))
    z = z_scores(np.array([1.0, 4.0]), np.array([0.0, 1.0]), np.array([4.0, 9.0]))
    np.testing.assert_allclose(z, [0.5, 1.0])
    with pytest.raises(ValueError, match="positive variance"):
        z_scores(np.ones(2), np.zeros(2), np.array([1.0, 0.0]))


def test_cli_options_and_the_missing_ray_message(request):
    import argparse

    from l4acados.study.cli import add_study_arguments, runner_options

    p = argparse.ArgumentParser()
    add_study_arguments(p)
    a = p.parse_args(["--workers", "3", "--seeds", "4", "--resume"])
    assert runner_options(a) == {"workers": 3, "ray": None, "resume": True} and a.seeds == 4
    assert p.parse_args(["--ray"]).ray == "local"
    assert p.parse_args(["--ray", "auto"]).ray == "auto"
    with pytest.raises(SystemExit):
        p.parse_args(["--workers", "0"])
    request.getfixturevalue("without_ray")  # from here on
    with pytest.raises(SystemExit, match=r"pip install 'l4acados\[ray\]'"):
        runner_options(p.parse_args(["--ray", "auto"]))
