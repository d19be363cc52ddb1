"""The cart-pole demo runs end to end (short mode) and the residual closes the model gap."""

from __future__ import annotations

import json

from l4acados.cli import main


def test_pendulum_demo_short(tmp_path, capsys):
    assert main(["pendulum", "--out", str(tmp_path), "--steps", "15"]) == 0
    out = capsys.readouterr().out
    assert "nominal + residual" in out
    data = json.loads((tmp_path / "cartpole.json").read_text())
    assert (tmp_path / "cartpole.png").stat().st_size > 10_000
    nominal, corrected, exact = (data[k]["cost"] for k in data)
    # the residual model is the exact model error: same closed loop as the exact model
    assert abs(corrected - exact) < 1e-6 * exact
    assert nominal > corrected


def test_cli_usage(capsys):
    assert main([]) == 2
    assert main(["--help"]) == 0
    assert "pendulum" in capsys.readouterr().out
    assert main(["no-such-command"]) == 2
