"""The suite's file order under ``--dist loadfile`` (``tests/_schedule.py``): the costed
files first, costliest first, the others in xdist's order; the table names real files."""

from __future__ import annotations

from collections import OrderedDict
from pathlib import Path

from _schedule import COST, costliest_first

REPO = Path(__file__).resolve().parents[1]


def test_cost_table_names_existing_test_files():
    missing = [name for name in COST if not (REPO / name).is_file()]
    assert not missing, f"tests/_schedule.py COST names files that are gone: {missing}"
    assert all(name.startswith("tests/") and v > 0 for name, v in COST.items())


def test_costliest_file_is_handed_out_first_then_xdist_order():
    # xdist's queue: most tests first; the costs below reorder the costed files only
    queue = OrderedDict((name, {}) for name in ("a.py", "b.py", "c.py", "d.py", "e.py"))
    cost = {"c.py": 5.0, "e.py": 50.0, "b.py": 0.0}
    order = []
    while queue:
        costliest_first(queue, cost)
        order.append(queue.popitem(last=False)[0])
    assert order == ["e.py", "c.py", "a.py", "b.py", "d.py"]


def test_xdist_runs_the_costed_file_first(tmp_path):
    """The hook is xdist's scheduler under ``--dist loadfile`` (one worker: the order the
    files are handed out is the order they run in)."""
    import os
    import subprocess
    import sys

    (tmp_path / "conftest.py").write_text(
        "import _schedule\n"
        "from _schedule import pytest_xdist_make_scheduler  # noqa: F401\n"
        "_schedule.COST.clear()\n"
        "_schedule.COST['test_c.py'] = 1.0\n")
    for name, n in (("a", 3), ("b", 2), ("c", 1)):  # xdist alone: a, b, c
        (tmp_path / f"test_{name}.py").write_text(
            "".join(f"def test_{name}{i}():\n    pass\n" for i in range(n)))
    env = dict(os.environ, PYTHONPATH=str(REPO / "tests") + os.pathsep
               + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.run([sys.executable, "-m", "pytest", "-n", "1", "--dist", "loadfile",
                           "-v", "-p", "no:cacheprovider", "-p", "no:randomly"],
                          cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    ran = [line.split("::")[0].split()[-1] for line in proc.stdout.splitlines()
           if "PASSED" in line and "::" in line]
    files = list(dict.fromkeys(ran))
    assert files == ["test_c.py", "test_a.py", "test_b.py"], proc.stdout[-2000:]
