"""The README's python blocks run as they stand, in order, as one script, from an empty
directory (the first example: a small OCP, an MLP and a GP; then the batched one), and
print no acados C output."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from _cli import C_LINE, SRC

README = Path(__file__).resolve().parents[1] / "README.md"

CHECKS = '''
import json as _json
assert X.shape == (21, 2) and U.shape == (20, 1), (X.shape, U.shape)
assert status == 0 and abs(float(u0[0])) <= 5.0 + 1e-9
assert Xb.shape == (8, 21, 2) and Ub.shape == (8, 20, 1)
print("README-RESULT " + _json.dumps({"u0": float(u0[0]), "X1": X[1].tolist(),
      "U0": U0.ravel().tolist(), "loss": float(loss)}))
'''


def python_blocks(text: str) -> list[str]:
    return re.findall(r"^```python\n(.*?)^```", text, flags=re.DOTALL | re.MULTILINE)


def test_readme_keeps_its_two_commands_at_the_top():
    head = README.read_text().split("\n## ", 1)[0]
    assert "make test" in head and "make demo" in head


@pytest.mark.slow
def test_readme_python_blocks_run(tmp_path):
    pytest.importorskip("torch")
    pytest.importorskip("gpytorch")
    blocks = python_blocks(README.read_text())
    assert len(blocks) >= 3, "expected the MLP, the GP and the batched example"
    script = "\n".join(blocks) + CHECKS
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    env = dict(os.environ)
    env["PYTHONPATH"] = str(SRC) + os.pathsep + env.get("PYTHONPATH", "")
    env.pop("L4ACADOS_VERBOSE", None)
    proc = subprocess.run([sys.executable, "-c", script], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert not C_LINE.search(proc.stdout), proc.stdout
    assert not list(cwd.iterdir()), "the README example wrote into the working directory"
    line = next(ln for ln in proc.stdout.splitlines() if ln.startswith("README-RESULT "))
    res = json.loads(line.split(" ", 1)[1])
    # from p = 1 at rest, the cart is pushed back towards 0 at full force
    assert res["u0"] == pytest.approx(-5.0, abs=1e-6)
    assert res["X1"][0] < 1.0
    assert res["loss"] < 1e-4  # the MLP learned the friction residual
    # the batch: instances left of 0 are pushed right, right of 0 pushed left
    assert res["U0"][0] > 0 > res["U0"][-1]
