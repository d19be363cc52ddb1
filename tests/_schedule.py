"""Order of the test files under ``pytest -n 2 --dist loadfile`` (``make test``, CI).

xdist's ``loadfile`` hands out whole files, by default those with the most tests first. The
files that take longest here have few tests (one fresh-venv install, one benchmark run, a
module fixture that runs a study), so they came last and one worker ran the last of them
alone while the other had nothing left. With ``--dist loadfile`` the scheduler below hands
out the files of :data:`COST` first, the costliest first (longest-processing-time-first),
then the others in xdist's own order: the many short files fill in at the end and the two
workers finish close together. Which tests run, and in which process each file runs
(one file, one worker), is as before; only the order of the files changes.

:data:`COST` holds the seconds a file took in a suite run (PyPI acados, cold build cache, 2
workers, files of 5 s and more; the order is what counts, not the values). A file missing
from it is scheduled as xdist does; refresh the table from ``--durations=0`` when a file's
cost changes much.
"""

from __future__ import annotations

import pytest

#: seconds per test file (setup + call + teardown of its tests, summed), costliest first
COST: dict[str, float] = {
    "tests/examples/test_lane_change.py": 109.0,
    "tests/examples/test_race_car.py": 101.0,
    "tests/test_exact_hessian_terms.py": 77.0,
    "tests/test_equivalence.py": 63.0,
    "tests/test_learned_fronts.py": 52.0,
    "tests/test_ocp_features.py": 43.0,
    "tests/examples/test_race_car_study.py": 41.0,
    "tests/test_sqp_equivalence.py": 37.0,
    "tests/test_pip_install.py": 37.0,
    "tests/test_build_cache.py": 29.0,
    "tests/examples/test_learned_terminal_cost.py": 29.0,
    "tests/examples/test_nn_benchmark.py": 24.0,
    "tests/test_docs.py": 23.0,
    "tests/test_acados_install.py": 21.0,
    "tests/test_hessian_benchmark.py": 20.0,
    "tests/test_gp_race_profile_benchmark.py": 20.0,
    "tests/test_pytorch_jacobian_benchmark.py": 15.0,
    "tests/test_pendulum_demo.py": 16.0,
    "tests/study/test_runner.py": 14.0,
    "tests/test_exact_hessian.py": 14.0,
    "tests/test_cli.py": 12.0,
    "tests/test_gp_profile_benchmark.py": 12.0,
    "tests/test_learned_terms.py": 11.0,
    "tests/models/test_pytorch_compiled.py": 10.0,
    "tests/models/test_hessian.py": 9.0,
    "tests/test_readme.py": 9.0,
    "tests/test_batch_benchmark.py": 9.0,
    "tests/test_glue_benchmark.py": 9.0,
    "tests/test_closed_loop_gp.py": 8.0,
    "tests/test_batch_residual_learning_mpc.py": 8.0,
    "tests/examples/test_learned_constraint.py": 8.0,
    "tests/examples/test_batch_montecarlo.py": 7.0,
    "tests/test_zogpmpc_qp_bounds.py": 6.0,
    "tests/test_zogpmpc_learned_constraint.py": 5.0,
    "tests/models/test_gp_online_drift.py": 5.0,
}


def costliest_first(workqueue, cost: dict[str, float] = COST) -> None:
    """Move the costliest file of ``workqueue`` (xdist's ordered ``{file: tests}``) to its
    front; files without a cost keep their place."""
    scope = max(workqueue, key=lambda s: cost.get(s, 0.0))
    if cost.get(scope, 0.0) > 0.0:
        workqueue.move_to_end(scope, last=False)


@pytest.hookimpl(optionalhook=True)
def pytest_xdist_make_scheduler(config, log):
    """``--dist loadfile`` with :data:`COST`'s files first (other modes: xdist's own)."""
    if config.getvalue("dist") != "loadfile":
        return None
    from xdist.scheduler import LoadFileScheduling

    class CostFirstFileScheduling(LoadFileScheduling):
        def _assign_work_unit(self, node) -> None:
            costliest_first(self.workqueue)
            super()._assign_work_unit(node)

    return CostFirstFileScheduling(config, log)
