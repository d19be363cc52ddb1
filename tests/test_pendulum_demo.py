"""The cart-pole demo runs end to end (quick mode, as a user runs it) and the residual
closes the model gap."""

from __future__ import annotations

import json
from pathlib import Path

from _cli import run_cli, table_rows
from l4acados.cli import main


def test_pendulum_demo_quick(tmp_path):
    # SQP with the external linearization here, SQP-RTI embedded in test_cli.py
    proc = run_cli(["pendulum", "--quick", "--linearization", "external", "--no-progress",
                    "--out", str(tmp_path)], Path.cwd())
    rows = {r[0]: r for r in table_rows(proc.stdout)[1:]}
    assert set(rows) == {"nominal (m=0.1)", "nominal + residual", "exact (m=0.6)"}
    assert "15 steps" in proc.stdout and "SQP, external linearization" in proc.stdout
    data = json.loads((tmp_path / "cartpole.json").read_text())
    assert (tmp_path / "cartpole.png").stat().st_size > 10_000
    nominal, corrected, exact = (data[k]["cost"] for k in data)
    assert len(data["exact (m=0.6)"]["X"]) == 16
    # the residual model is the exact model error: same closed loop as the exact model
    assert abs(corrected - exact) < 1e-6 * exact
    assert nominal > corrected
    assert all(d["failed_solves"] == 0 for d in data.values())


def test_cli_usage(capsys):
    assert main([]) == 2
    assert main(["--help"]) == 0
    assert "pendulum" in capsys.readouterr().out
    assert main(["no-such-command"]) == 2
