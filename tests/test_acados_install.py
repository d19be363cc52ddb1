"""Which acados is used, and what happens when it is broken (issue: run on the acados
people actually have).

These tests run on whichever acados the suite runs on (the PyPI build for ``make test``,
``$ACADOS_SOURCE_DIR`` for ``make test-acados-source``). Everything that needs a fresh
process (acados is located once per process) runs in a subprocess.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

import l4acados
from l4acados import _compat
from l4acados._acados import acados
from l4acados.build import build_ocp_solver, problem_key
from l4acados.controllers.residual_learning_mpc import ResidualLearningMPC
from l4acados.errors import AcadosNotFoundError
from l4acados.examples.pendulum.model import CartPoleParameters, cartpole_ocp

REPO = Path(__file__).resolve().parents[1]


def _run(code: str, env_update: dict[str, str | None], timeout: float = 300) -> \
        subprocess.CompletedProcess:
    env = dict(os.environ)
    for k, v in env_update.items():
        if v is None:
            env.pop(k, None)
        else:
            env[k] = v
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], env=env,
                          capture_output=True, text=True, timeout=timeout)


_PROBE = """
import l4acados
from l4acados.errors import AcadosNotFoundError
try:
    l4acados.acados_installation()
except AcadosNotFoundError as exc:
    print("ERROR:" + str(exc))
else:
    print("OK")
"""


def _probe(root: Path | str) -> str:
    proc = _run(_PROBE, {"ACADOS_SOURCE_DIR": str(root), "TERA_PATH": None})
    assert proc.returncode == 0, proc.stderr
    return proc.stdout.strip()


# ------------------------------------------------------------------ which acados
def test_the_expected_acados_is_in_use():
    """``make test-acados-source`` sets L4ACADOS_EXPECT_ACADOS=source: a run that meant to
    test acados from source must not quietly run on the PyPI build."""
    inst = acados()
    expected = os.environ.get("L4ACADOS_EXPECT_ACADOS",
                              "source" if os.environ.get("ACADOS_SOURCE_DIR") and
                              os.environ.get("ACADOS_SOURCE_DIR") !=
                              os.environ.get("L4ACADOS_PYPI_ACADOS_ROOT") else "pypi")
    assert inst.kind == expected
    assert (inst.lib_dir / "libacados.so").exists()
    assert inst.fingerprint and inst.casadi_version
    if inst.kind == "source":
        assert inst.root == Path(os.environ["ACADOS_SOURCE_DIR"]).resolve()
        assert _compat.has_batch_solver()
        assert inst.renderer_version[0].isdigit()


def test_public_acados_template_is_the_one_in_use():
    at = l4acados.acados_template()
    assert Path(at.__file__).resolve().parent == acados().template_dir
    import acados_template  # the same module, whichever acados

    assert acados_template is at
    assert l4acados.acados_installation() is acados()


def test_plain_import_of_acados_template_works_with_a_source_acados():
    """acados' own install (``pip install -e interfaces/acados_template``): a user's script
    imports acados_template first, then l4acados uses that very module."""
    if acados().kind != "source":
        code = """
        import l4acados
        at = l4acados.acados_template()
        from acados_template import AcadosOcp
        assert AcadosOcp is at.AcadosOcp
        print("OK")
        """
    else:
        code = """
        from acados_template import AcadosOcp
        import l4acados
        assert l4acados.acados_template().AcadosOcp is AcadosOcp
        print("OK")
        """
    proc = _run(code, {})
    assert proc.returncode == 0 and proc.stdout.strip() == "OK", proc.stderr


def test_build_info_names_the_acados_and_the_key_depends_on_it(cache_dir, monkeypatch):
    ocp = cartpole_ocp(N=8, name="cp_key")
    _, info = build_ocp_solver(ocp, cache_dir=cache_dir, use_cython=False)
    inst = acados()
    assert info.acados["kind"] == inst.kind and info.acados["fingerprint"] == inst.fingerprint
    assert info.acados["root"] == str(inst.root) and "openmp" in info.acados
    meta = json.loads((info.directory / "l4acados_build.json").read_text())
    assert meta["acados_fingerprint"] == inst.fingerprint
    key = problem_key(_compat_ready(ocp), kind="ocp", interface="cython")
    other = dataclasses.replace(inst, fingerprint="another-acados")
    monkeypatch.setattr("l4acados.build.acados", lambda: other)
    assert problem_key(_compat_ready(ocp), kind="ocp", interface="cython") != key


def _compat_ready(ocp):
    import copy

    ocp = copy.deepcopy(ocp)
    _compat.make_consistent(ocp, "ocp")
    return ocp


# ------------------------------------------------------------------ horizon either way
@pytest.fixture(scope="module")
def horizon_pair(cache_dir):
    """The same cart-pole OCP with the horizon given as dims.N and as N_horizon."""
    par = CartPoleParameters()
    a = cartpole_ocp(par, N=12, name="cp_hor")
    b = cartpole_ocp(par, N=12, name="cp_hor")
    b.dims = type(b.dims)()  # dims as a fresh AcadosOcp has them: no N
    b.solver_options.N_horizon = 12
    return a, b


def test_horizon_written_either_way(horizon_pair, cache_dir):
    a, b = horizon_pair
    assert _compat.horizon(a) == _compat.horizon(b) == 12
    x0 = np.array([0.0, 0.4, 0.0, 0.0])
    res = []
    for ocp in (a, b):
        mpc = ResidualLearningMPC(ocp, cache_dir=cache_dir)
        assert mpc.N == 12
        for _ in range(3):
            mpc.solve_for_x0(x0)
        res.append(mpc.get_solution())
    np.testing.assert_allclose(res[0][0], res[1][0], atol=1e-12)
    np.testing.assert_allclose(res[0][1], res[1][1], atol=1e-12)


def test_inconsistent_horizon_is_rejected():
    ocp = cartpole_ocp(N=10, name="cp_bad_h")
    ocp.solver_options.N_horizon = 11
    with pytest.raises(ValueError, match="N_horizon = 11"):
        ResidualLearningMPC(ocp)


# ------------------------------------------------------------- broken ACADOS_SOURCE_DIR
def _fake_root(tmp_path: Path, *, template: str | None, renderer: str | None) -> Path:
    """A root with the real libraries and headers of the acados in use, and the given
    ``acados_template/__init__.py`` and ``bin/t_renderer`` (None: the real ones)."""
    inst = acados()
    root = tmp_path / "acados"
    (root / "bin").mkdir(parents=True)
    (root / "lib").symlink_to(inst.lib_dir)
    (root / "include").symlink_to(inst.include_dir)
    iface = root / "interfaces" / "acados_template"
    iface.mkdir(parents=True)
    if template is None:
        (iface / "acados_template").symlink_to(inst.template_dir)
    else:
        (iface / "acados_template").mkdir()
        (iface / "acados_template" / "__init__.py").write_text(template)
    tera = root / "bin" / "t_renderer"
    if renderer is None:
        tera.write_text("#!/bin/sh\necho t_renderer 0.2.1\n")
    else:
        tera.write_text(renderer)
    tera.chmod(0o755)
    return root


def test_source_dir_pointing_at_nothing(tmp_path):
    out = _probe(tmp_path / "nowhere")
    assert out.startswith("ERROR:") and "is not a folder" in out and "ACADOS_SOURCE_DIR" in out


def test_source_dir_without_libacados(tmp_path):
    (tmp_path / "lib").mkdir()
    out = _probe(tmp_path)
    assert out.startswith("ERROR:") and "libacados.so is missing" in out


def test_source_dir_with_unimportable_template(tmp_path):
    root = _fake_root(tmp_path, template="raise ImportError('broken on purpose')\n",
                      renderer=None)
    out = _probe(root)
    assert out.startswith("ERROR:") and "acados_template" in out and "cannot be imported" in \
        out and "broken on purpose" in out


def test_source_dir_with_failing_renderer(tmp_path):
    root = _fake_root(tmp_path, template="", renderer="#!/bin/sh\necho boom >&2\nexit 3\n")
    out = _probe(root)
    assert out.startswith("ERROR:") and "fails `--version`" in out and "t_renderer" in out


def test_source_dir_without_renderer(tmp_path):
    root = _fake_root(tmp_path, template="", renderer=None)
    (root / "bin" / "t_renderer").unlink()
    out = _probe(root)
    assert out.startswith("ERROR:") and "renderer" in out and "missing" in out


def test_not_found_error_is_an_import_error():
    assert issubclass(AcadosNotFoundError, ImportError)


# ---------------------------------------------------------------- a cache that heals
_BUILD = """
import json, warnings
import numpy as np
from l4acados.controllers.residual_learning_mpc import ResidualLearningMPC
from l4acados.examples.pendulum.model import cartpole_ocp
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    mpc = ResidualLearningMPC(cartpole_ocp(N=6, name="cp_heal"), cache_dir={cache!r})
u = mpc.solve_for_x0(np.array([0.0, 0.3, 0.0, 0.0]))
print(json.dumps({{"cached": mpc.build_info.cached, "dir": str(mpc.build_info.directory),
                  "u": float(u[0]),
                  "warnings": [str(w.message) for w in caught
                               if "rebuild" in str(w.message)]}}))
"""


def _build_in_subprocess(cache: Path) -> dict:
    proc = _run(_BUILD.format(cache=str(cache)), {})
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def healing_cache(tmp_path_factory):
    cache = tmp_path_factory.mktemp("heal-cache")
    first = _build_in_subprocess(cache)
    assert not first["cached"]
    return cache, first


def _solver_library(directory: str) -> Path:
    """The library the controller loads: the Cython extension, else the ctypes library."""
    pyx = Path(directory) / "acados_ocp_solver_pyx.so"
    return pyx if pyx.exists() else next(Path(directory).glob("libacados_ocp_solver_*.so"))


def test_truncated_library_is_rebuilt_once(healing_cache):
    cache, first = healing_cache
    lib = _solver_library(first["dir"])
    lib.write_bytes(lib.read_bytes()[:4096])  # truncated
    again = _build_in_subprocess(cache)
    assert again["dir"] == first["dir"]
    assert len(again["warnings"]) == 1 and Path(first["dir"]).name in again["warnings"][0]
    assert again["u"] == pytest.approx(first["u"], abs=1e-12)
    third = _build_in_subprocess(cache)  # healed: a plain cache hit now
    assert third["cached"] and not third["warnings"]


def test_missing_library_is_rebuilt(healing_cache):
    cache, first = healing_cache
    _solver_library(first["dir"]).unlink()
    again = _build_in_subprocess(cache)
    assert len(again["warnings"]) == 1
    assert again["u"] == pytest.approx(first["u"], abs=1e-12)


def test_entry_of_another_acados_is_rebuilt(healing_cache):
    cache, first = healing_cache
    marker = Path(first["dir"]) / "l4acados_build.json"
    meta = json.loads(marker.read_text())
    meta["acados_fingerprint"] = "built-with-another-acados"
    marker.write_text(json.dumps(meta))
    again = _build_in_subprocess(cache)
    assert not again["cached"] and len(again["warnings"]) == 1
    assert "another acados" in again["warnings"][0]
    assert json.loads(marker.read_text())["acados_fingerprint"] == acados().fingerprint


def test_second_load_failure_raises_build_error(cache_dir, monkeypatch):
    from l4acados import build
    from l4acados.errors import BuildError, L4acadosWarning

    ocp = cartpole_ocp(N=5, name="cp_heal2")
    build_ocp_solver(ocp, cache_dir=cache_dir, use_cython=False)  # a cached entry

    def broken(entry):
        raise ImportError("cannot read file data")

    monkeypatch.setattr(build, "_load", broken)
    with pytest.warns(L4acadosWarning, match="failed to load"), \
            pytest.raises(BuildError, match="still does not load"):
        build_ocp_solver(ocp, cache_dir=cache_dir, use_cython=False)  # (a rebuild: ctypes's
        # is ~10x faster; the healing does not depend on the interface)


# ------------------------------------------------------------------- info and cache CLI
def test_info_json_reports_the_installation(tmp_path):
    proc = _run("import sys; from l4acados.cli import main; sys.exit(main(['info', '--json']))",
                {})
    assert proc.returncode == 0, proc.stderr
    info = json.loads(proc.stdout)
    inst = acados()
    assert info["acados"]["ok"] and info["acados"]["kind"] == inst.kind
    assert info["acados"]["root"] == str(inst.root)
    assert isinstance(info["acados"]["openmp"], bool)
    assert info["casadi"]["version"] == inst.casadi_version
    for name in ("torch", "gpytorch", "jax"):
        assert name in info
    assert "folder" in info["cache"] and info["cache"]["solvers"] >= 0
    text = _run("from l4acados.cli import main; main(['info'])", {})
    assert "acados" in text.stdout and "renderer" in text.stdout and "cache" in text.stdout


def test_info_reports_a_broken_acados(tmp_path):
    proc = _run("import sys; from l4acados.cli import main; sys.exit(main(['info', '--json']))",
                {"ACADOS_SOURCE_DIR": str(tmp_path / "nowhere")})
    assert proc.returncode == 1
    info = json.loads(proc.stdout)
    assert not info["acados"]["ok"] and "is not a folder" in info["acados"]["error"]


def test_cache_clear(healing_cache):
    cache, _ = healing_cache
    assert [p for p in (cache / "solvers").iterdir() if p.is_dir()]
    from l4acados.cli import main

    assert main(["cache", "clear", "--cache-dir", str(cache)]) == 0
    assert not [p for p in (cache / "solvers").iterdir() if p.is_dir()]


def test_acados_libraries_do_not_replace_torchs_blas(cache_dir):
    """The PyPI build's libqpOASES_e exports dgemm_/dpotrf_: loaded globally it replaced
    the BLAS of a torch imported later, and GPyTorch's Cholesky crashed (SIGSEGV)."""
    pytest.importorskip("torch")
    code = f"""
    import numpy as np
    from l4acados.controllers.residual_learning_mpc import ResidualLearningMPC
    from l4acados.examples.pendulum.model import cartpole_ocp
    mpc = ResidualLearningMPC(cartpole_ocp(N=5, name="cp_blas"), cache_dir={str(cache_dir)!r})
    mpc.solve_for_x0(np.array([0.0, 0.3, 0.0, 0.0]))
    mpc2 = ResidualLearningMPC(cartpole_ocp(N=5, name="cp_blas"), use_cython=False,
                               cache_dir={str(cache_dir)!r})
    mpc2.solve_for_x0(np.array([0.0, 0.3, 0.0, 0.0]))
    import torch
    A = torch.randn(600, 600, dtype=torch.float64)
    A = A @ A.T + 600 * torch.eye(600, dtype=torch.float64)
    L = torch.linalg.cholesky(A)
    print(float((L @ L.T - A).abs().max()))
    """
    proc = _run(code, {})
    assert proc.returncode == 0, f"exit {proc.returncode}: {proc.stderr[-2000:]}"
    assert float(proc.stdout.strip().splitlines()[-1]) < 1e-8
