"""The command line as a user meets it, in subprocesses: every command's quick mode exits 0
with its table and no acados C lines on stdout (race, lane-change, bench nn,
batch-montecarlo and pendulum's SQP mode are run by their own tests through the same
helper, ``_cli.run_cli``: one run per command; pendulum --rti here), help and
usage lines, one-line errors with exit status 1, ``--debug``, ``--verbose``, and
``l4acados info`` without importing torch or jax."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from _cli import C_LINE, SRC, run_cli, table_rows
from l4acados.cli import COMMANDS, main

TESTS = Path(__file__).resolve().parent


@pytest.fixture
def cwd(tmp_path):
    d = tmp_path / "cwd"
    d.mkdir()
    yield d
    assert not list(d.iterdir()), "a command wrote into the working directory"


# ------------------------------------------------------------------ quick modes
def test_pendulum_rti_swing_up_runs_through(cwd, tmp_path):
    """`pendulum --rti` failed with an infeasible QP at step 41 of the nominal controller
    (its wrong model swung the cart out of the hard tip constraint's reach); the soft
    constraint keeps every QP feasible: every solve succeeds, and the residual corrects
    the model (the nominal controller loses the pole)."""
    out = tmp_path / "rti"
    proc = run_cli(["pendulum", "--rti", "--steps", "45", "--no-progress", "--out", str(out)],
                   cwd)
    rows = {r[0]: r for r in table_rows(proc.stdout)[1:]}
    assert set(rows) == {"nominal (m=0.1)", "nominal + residual", "exact (m=0.6)"}
    assert all(r[4] == "0" for r in rows.values())  # failed solves
    assert rows["nominal + residual"][3] == rows["exact (m=0.6)"][3] == "yes"
    assert rows["nominal (m=0.1)"][3] == "no"
    data = json.loads((out / "cartpole.json").read_text())
    assert data["nominal + residual"]["cost"] == pytest.approx(data["exact (m=0.6)"]["cost"],
                                                               rel=1e-6)
    assert "building the OCP solver" in proc.stderr or "building" not in proc.stderr


# ------------------------------------------------------------------ help and usage
def test_top_level_usage_lists_every_command():
    proc = subprocess.run([sys.executable, "-m", "l4acados", "--help"], capture_output=True,
                          text=True, env={**os.environ, "PYTHONPATH": str(SRC)})
    assert proc.returncode == 0
    for name in COMMANDS:
        assert f"  {name} " in proc.stdout, name
    assert "bench-nn" not in proc.stdout and "--verbose" in proc.stdout


@pytest.mark.parametrize("argv, usage", [
    (["demo", "--help"], "usage: l4acados demo"),
    (["race", "--help"], "usage: l4acados race"),
    (["pendulum", "--help"], "usage: l4acados pendulum"),
    (["lane-change", "--help"], "usage: l4acados lane-change"),
    (["batch-montecarlo", "--help"], "usage: l4acados batch-montecarlo"),
    (["bench", "nn", "--help"], "usage: l4acados bench nn"),
    (["bench-nn", "--help"], "usage: l4acados bench nn"),
    (["bench", "--help"], "usage: l4acados bench NAME"),
    (["info", "--help"], "usage: l4acados info"),
    (["cache", "--help"], "usage: l4acados cache"),
])
def test_help_and_usage_lines(argv, usage, capsys):
    with pytest.raises(SystemExit) as exc:
        code = main(argv)
        raise SystemExit(code)
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith(usage), out[:200]


@pytest.mark.parametrize("name", [n for n in COMMANDS if n != "demo"])
def test_every_option_says_what_it_does(name, capsys, monkeypatch):
    """Every option of every command has a help text (argument groups included)."""
    import argparse
    import importlib

    seen = []
    original = argparse._ActionsContainer.add_argument

    def spy(self, *args, **kwargs):
        seen.append((args, kwargs.get("help")))
        return original(self, *args, **kwargs)

    monkeypatch.setattr(argparse._ActionsContainer, "add_argument", spy)
    module, _, func = COMMANDS[name][0].partition(":")
    with pytest.raises(SystemExit):
        getattr(importlib.import_module(module), func or "main")(["--help"])
    capsys.readouterr()
    missing = [a for a, h in seen if not h and a != ("-h", "--help")]
    assert seen and not missing, f"{name}: options without help: {missing}"


def test_unknown_command_and_missing_benchmark(capsys):
    assert main(["no-such-command"]) == 2
    assert "unknown command 'no-such-command'" in capsys.readouterr().err
    assert main(["bench"]) == 2
    assert main(["bench", "warp"]) == 2
    assert "unknown command 'bench warp'" in capsys.readouterr().err


# ------------------------------------------------------------------ errors
def _run_failing(*extra: str) -> subprocess.CompletedProcess:
    code = ("import sys; from l4acados import cli; "
            "cli.COMMANDS['failing'] = ('_cli_failing', 'a real infeasible QP'); "
            f"sys.exit(cli.main(['failing', *{list(extra)!r}]))")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(SRC), str(TESTS)])}
    env.pop("L4ACADOS_VERBOSE", None)
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env=env, timeout=600)


def test_a_solver_failure_is_one_line_with_exit_status_1():
    proc = _run_failing()
    assert proc.returncode == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    errors = [ln for ln in proc.stderr.splitlines() if "error:" in ln]
    assert errors == ["l4acados failing: error: the solver failed: acados feedback returned "
                      "status 4 (the QP solver failed). Try fewer or shorter steps, looser "
                      "bounds or softer constraints; --verbose shows acados' own messages, "
                      "--debug the traceback"], proc.stderr
    assert "acados reported 1 failed QP (status " in proc.stderr
    assert not C_LINE.search(proc.stdout)
    debug = _run_failing("--debug")
    assert debug.returncode == 1 and "Traceback" in debug.stderr
    assert "SolverError" in debug.stderr
    verbose = _run_failing("--verbose")
    assert verbose.returncode == 1 and C_LINE.search(verbose.stdout)


def test_bad_input_is_one_line_with_exit_status_1(cwd, tmp_path):
    proc = run_cli(["batch-montecarlo", "--n-batch", "0", "--out", str(tmp_path)], cwd,
                   expect_rc=2)
    assert proc.stderr.strip().splitlines()[-1].endswith("--n-batch >= 1, got 60 and 0")
    proc = run_cli(["race", "--quick", "--rows", "nosuch", "--out", str(tmp_path)], cwd,
                   expect_rc=1)
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert proc.stderr.startswith("l4acados race: unknown rows ['nosuch']; expected keys")
    proc = run_cli(["bench", "nn", "--quick", "--horizons", "0", "--out", str(tmp_path)], cwd,
                   expect_rc=1)
    assert "--horizons: expected integers >= 1, got 0" in proc.stderr
    proc = run_cli(["pendulum", "--steps", "0", "--out", str(tmp_path)], cwd, expect_rc=2)
    assert "--steps: expected a positive number of steps, got 0" in proc.stderr


# ------------------------------------------------------------------ info
def test_info_imports_neither_torch_nor_jax(cwd):
    code = ("import sys; from l4acados.cli import main; rc = main(['info']); "
            "heavy = [m for m in ('torch', 'jax', 'gpytorch', 'ray') if m in sys.modules]; "
            "sys.stderr.write('HEAVY %s\\n' % heavy); sys.exit(rc)")
    env = {**os.environ, "PYTHONPATH": str(SRC)}
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env=env, cwd=cwd, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "HEAVY []" in proc.stderr
    for name in ("acados", "casadi", "torch", "jax", "cache"):
        assert any(ln.startswith(name) for ln in proc.stdout.splitlines()), name
    info = json.loads(run_cli(["info", "--json"], cwd).stdout)
    assert info["numpy"]["installed"] and "cuda" not in info["torch"]
    assert " solvers, " in run_cli(["cache", "info"], cwd).stdout


def test_info_import_checks_that_packages_import():
    from l4acados.info import _package

    pkg = _package("numpy", do_import=True)
    assert pkg["installed"] and pkg["version"] == __import__("numpy").__version__
    missing = _package("no_such_package_l4a", do_import=True)
    assert not missing["installed"] and "ModuleNotFoundError" in missing["error"]
    assert not _package("no_such_package_l4a")["installed"]
