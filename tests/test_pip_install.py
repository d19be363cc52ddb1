"""``pip install .`` into a fresh virtual environment, no Makefile: a user's first steps.

On the PyPI acados (``make test``): a fresh venv with ``pip install .`` must end with a
working casadi and build and solve a cart-pole with a residual model; should pip leave the
slimmed casadi of comma-deps-acados in place, the first use must fail with an error that
says exactly what to run, and after running it everything must work.

On acados from source (``make test-acados-source``): the venv gets l4acados and its
requirements *without* the PyPI acados, plus acados' own Python interface (installed as a
user would, ``pip install $ACADOS_SOURCE_DIR/interfaces/acados_template``), and must solve
the same problem: the PyPI acados is not needed at all.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from l4acados._acados import acados

REPO = Path(__file__).resolve().parents[1]
CONSTRAINTS = REPO / "constraints.txt"

RUN = textwrap.dedent("""
    def run():
        import numpy as np
        import l4acados
        from l4acados import ResidualLearningMPC
        from l4acados.examples.pendulum.model import CartPoleParameters, cartpole_ocp
        from l4acados.examples.pendulum.demo import residual_of
        from l4acados.models.callable import FiniteDifferenceResidualModel

        nominal, true = CartPoleParameters(), CartPoleParameters(pole_mass=0.3)
        g = FiniteDifferenceResidualModel(residual_of(true, nominal), output_dim=4)
        mpc = ResidualLearningMPC(cartpole_ocp(nominal, N=20, name="cp_pip"), np.eye(4), g)
        x = np.array([0.0, 0.5, 0.0, 0.0])
        statuses = []
        for _ in range(5):
            mpc.solve_for_x0(x)
            statuses.append(mpc.get_stats()["status"])
        X, U = mpc.get_solution()
        inst = l4acados.acados_installation()
        return {"kind": inst.kind, "statuses": statuses, "U": U.tolist(), "X": X.tolist(),
                "final_angle": float(abs(X[-1, 1]))}
""")
# the installed package runs this; the test process runs RUN itself with the working tree
SOLVE = RUN + "\nimport json\nprint(json.dumps(run()))\n"


def _pip(venv: Path, *args: str) -> None:
    proc = subprocess.run([str(venv / "bin" / "python"), "-m", "pip", "install", "--quiet",
                           "--disable-pip-version-check", *args],
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, f"pip install {' '.join(args)} failed:\n{proc.stderr[-3000:]}"


def _solve(venv: Path, env: dict[str, str]) -> subprocess.CompletedProcess:
    return subprocess.run([str(venv / "bin" / "python"), "-c", SOLVE], capture_output=True,
                          text=True, timeout=900, env=env, cwd=venv)


@pytest.mark.slow
def test_fresh_venv_pip_install_builds_and_solves(tmp_path):
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=300)
    env = {k: v for k, v in os.environ.items()
           if not k.startswith(("ACADOS_", "TERA_PATH", "L4ACADOS_"))}
    env["L4ACADOS_CACHE_DIR"] = str(tmp_path / "cache")
    source = acados().kind == "source"
    if source:
        sys.path.insert(0, str(REPO / "scripts"))
        from dependencies import requirements

        _pip(venv, "-c", str(CONSTRAINTS),
             *requirements(False, {"comma-deps-acados"}))
        _pip(venv, "--no-deps", str(REPO))
        _pip(venv, str(acados().root / "interfaces" / "acados_template"))
        env["ACADOS_SOURCE_DIR"] = str(acados().root)
    else:
        _pip(venv, "-c", str(CONSTRAINTS), str(REPO))

    proc = _solve(venv, env)
    if proc.returncode != 0 and not source:
        # the only first-use failure allowed: the slimmed casadi, with the exact fix
        m = re.search(r"`(python -m pip install --force-reinstall --no-deps casadi)`",
                      proc.stderr)
        assert m, f"first use failed without saying what to run:\n{proc.stderr[-3000:]}"
        _pip(venv, "--force-reinstall", "--no-deps", "-c", str(CONSTRAINTS), "casadi")
        proc = _solve(venv, env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    import json

    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["kind"] == ("source" if source else "pypi")
    assert out["statuses"] == [0] * 5
    # the installed package computes what this working tree computes, in process
    ns: dict = {}
    exec(RUN, ns)  # noqa: S102 - the script above, run here for the reference
    ref = ns["run"]()
    assert ref["statuses"] == [0] * 5 and ref["kind"] == out["kind"]
    assert np.max(np.abs(np.asarray(ref["U"]))) > 1e-1  # a non-trivial plan
    np.testing.assert_allclose(out["U"], ref["U"], rtol=0, atol=1e-8)
    np.testing.assert_allclose(out["X"], ref["X"], rtol=0, atol=1e-8)
    no_pypi = subprocess.run([str(venv / "bin" / "python"), "-c", "import acados"],
                             capture_output=True, timeout=60)
    assert (no_pypi.returncode != 0) == source
    assert not list(venv.glob("*.json")) and not (venv / "c_generated_code").exists()
