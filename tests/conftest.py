"""Shared test configuration.

Solvers are built into ``<repo>/.cache/test-solvers`` (git-ignored): a fresh clone builds
them once, later runs reuse them through the build cache. Tests never write into the
working directory. With ``L4ACADOS_REQUIRE_OPTIONAL=1`` (set by ``.ci/run``) a missing
optional framework fails instead of skipping (:mod:`_ci_strict`).
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from _ci_strict import (  # noqa: F401 - hooks of the CI mode
    pytest_configure,
    pytest_make_collect_report,
    pytest_runtest_makereport,
)
from _schedule import pytest_xdist_make_scheduler  # noqa: F401 - the costliest files first

REPO = Path(__file__).resolve().parents[1]
TEST_CACHE = REPO / ".cache" / "test-solvers"
os.environ.setdefault("L4ACADOS_CACHE_DIR", str(TEST_CACHE))


@pytest.fixture(scope="session")
def cache_dir() -> Path:
    """The build cache every test solver goes into."""
    path = Path(os.environ["L4ACADOS_CACHE_DIR"])
    path.mkdir(parents=True, exist_ok=True)
    return path


@pytest.fixture(autouse=True)
def _keep_cwd_clean(tmp_path_factory, monkeypatch):
    """Run every test from an empty directory of its own: nothing may land in the cwd.

    (Tests write their outputs into ``tmp_path``, which is a different directory.)
    """
    cwd = tmp_path_factory.mktemp("cwd")
    monkeypatch.chdir(cwd)
    yield
    leftovers = sorted(p.name for p in cwd.iterdir())
    assert not leftovers, f"test left files in the working directory: {leftovers}"
