"""The CI mode of the suite (:mod:`_ci_strict`): with ``L4ACADOS_REQUIRE_OPTIONAL=1`` a
``pytest.importorskip`` of a missing module fails (module level, fixture, test body), other
skips stay skips; without the variable it skips. Runs pytest on a small generated suite."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

TESTS = Path(__file__).resolve().parent

SUITE = {
    "conftest.py": f"""
        import sys
        sys.path.insert(0, {str(TESTS)!r})
        import pytest
        from _ci_strict import (pytest_configure, pytest_make_collect_report,
                                pytest_runtest_makereport)

        @pytest.fixture
        def missing_in_fixture():
            pytest.importorskip("l4a_no_such_module_b")
        """,
    "test_module_level.py": """
        import pytest
        pytest.importorskip("l4a_no_such_module_a")

        def test_never_runs():
            pass
        """,
    "test_inside.py": """
        import pytest

        def test_fixture(missing_in_fixture):
            pass

        def test_body():
            pytest.importorskip("l4a_no_such_module_c")

        def test_other_skip():
            pytest.skip("needs a CUDA device")

        def test_passes():
            pytest.importorskip("numpy")
        """,
}


def run_suite(tmp_path: Path, strict: bool) -> str:
    root = tmp_path / ("strict" if strict else "lenient")
    root.mkdir()
    for name, text in SUITE.items():
        (root / name).write_text(textwrap.dedent(text))
    env = {k: v for k, v in os.environ.items() if k != "L4ACADOS_REQUIRE_OPTIONAL"}
    if strict:
        env["L4ACADOS_REQUIRE_OPTIONAL"] = "1"
    cmd = [sys.executable, "-m", "pytest", "-q", "-rA", "-p", "no:cacheprovider", "-p",
           "no:xdist", "--continue-on-collection-errors", str(root)]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=root, timeout=300)
    return proc.stdout + proc.stderr


def test_missing_optional_modules_fail_in_ci_mode(tmp_path):
    out = run_suite(tmp_path, strict=True)
    for name in ("l4a_no_such_module_a", "l4a_no_such_module_b", "l4a_no_such_module_c"):
        assert name in out, out
    summary = out.strip().splitlines()[-1]
    # body: failed; fixture (setup) and module (collection): errors; the CUDA skip stays
    assert "1 failed" in summary and "2 errors" in summary and "1 skipped" in summary, out
    assert "1 passed" in summary, out
    assert "L4ACADOS_REQUIRE_OPTIONAL is set" in out


def test_they_skip_outside_ci_mode(tmp_path):
    summary = run_suite(tmp_path, strict=False).strip().splitlines()[-1]
    assert "failed" not in summary and "error" not in summary, summary
    assert "4 skipped" in summary and "1 passed" in summary, summary
