"""Shared test configuration.

Solvers are built into ``<repo>/.cache/test-solvers`` (git-ignored): a fresh clone builds
them once, later runs reuse them through the build cache. Tests never write into the
working directory.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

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
def _keep_cwd_clean(tmp_path, monkeypatch):
    """Run every test from an empty temporary directory: nothing may land in the cwd."""
    monkeypatch.chdir(tmp_path)
    yield
    leftovers = sorted(p.name for p in tmp_path.iterdir())
    assert not leftovers or all(n.startswith("pytest-out") for n in leftovers), (
        f"test left files in the working directory: {leftovers}")
