"""CI mode of the test suite: a missing optional framework fails instead of skipping.

``.ci/run`` sets ``L4ACADOS_REQUIRE_OPTIONAL=1``. Then

- the session refuses to start unless torch, gpytorch, jax and ray import
  (:func:`pytest_configure`: both ``make test`` and ``make test-acados-source`` install
  them), and
- any ``pytest.importorskip`` that would skip (at module level, in a fixture or in a test)
  is reported as a failure naming the module.

Without the variable (a user's checkout without some extras) such tests skip as before.
The hooks are imported into ``tests/conftest.py``.
"""

from __future__ import annotations

import importlib.util
import os

import pytest

ENV = "L4ACADOS_REQUIRE_OPTIONAL"
OPTIONAL = ("torch", "gpytorch", "jax", "ray")
_SKIP_TEXT = "could not import"


def required() -> bool:
    return os.environ.get(ENV, "").strip() not in ("", "0")


def _message(text: str) -> str:
    return (f"{ENV} is set (CI): a missing optional dependency fails instead of skipping; "
            f"{text}")


def pytest_configure(config) -> None:
    if not required():
        return
    missing = [m for m in OPTIONAL if importlib.util.find_spec(m) is None]
    if missing:
        raise pytest.UsageError(_message(f"not importable: {', '.join(missing)} (install "
                                         f"the extras: pip install -e '.[all]')"))


def _import_skip(excinfo) -> str | None:
    if excinfo is None or not excinfo.errisinstance(pytest.skip.Exception):
        return None
    text = str(excinfo.value)
    return text if _SKIP_TEXT in text else None


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(item, call):
    rep = yield
    text = _import_skip(call.excinfo) if required() else None
    if text is not None and rep.skipped:
        rep.outcome = "failed"
        rep.longrepr = _message(text)
    return rep


@pytest.hookimpl(wrapper=True)
def pytest_make_collect_report(collector):
    rep = yield
    if required() and rep.skipped:
        text = str(rep.longrepr[2] if isinstance(rep.longrepr, tuple) else rep.longrepr)
        if _SKIP_TEXT in text:
            rep.outcome = "failed"
            rep.longrepr = _message(text)
    return rep
