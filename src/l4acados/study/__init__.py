"""Studies: a list of tasks (row × seed × setting) → results, serially, on local worker
processes or on Ray, every finished task written at once, resumable.

>>> from l4acados.study import Task, run_tasks
>>> def square(settings, inputs):          # a module-level function in your own module
...     return {"y": settings["x"] ** 2}
>>> run = run_tasks([Task(f"x={x}", square, {"x": x}) for x in range(4)],
...                 out="outputs/squares", workers=2)      # or ray="auto"
>>> run.results()["x=3"]
{'y': 9}

See :mod:`l4acados.study.runner` for the guarantees and :mod:`l4acados.study.backends` for
where tasks run.
"""

from __future__ import annotations

from l4acados.study.encoding import from_jsonable as from_jsonable
from l4acados.study.encoding import to_jsonable as to_jsonable
from l4acados.study.runner import RESULTS_FILE as RESULTS_FILE
from l4acados.study.runner import StudyRun as StudyRun
from l4acados.study.runner import Task as Task
from l4acados.study.runner import TaskRecord as TaskRecord
from l4acados.study.runner import load_records as load_records
from l4acados.study.runner import run_tasks as run_tasks
from l4acados.study.runner import task_seed as task_seed
from l4acados.study.stats import Summary as Summary
from l4acados.study.stats import summarize as summarize

__all__ = ["RESULTS_FILE", "StudyRun", "Summary", "Task", "TaskRecord", "from_jsonable",
           "load_records", "run_tasks", "summarize", "task_seed", "to_jsonable"]
