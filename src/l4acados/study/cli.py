"""The command-line options every study command shares (``race``, ``lane-change``,
``bench nn``): ``--workers``, ``--ray [ADDRESS]``, ``--seeds``, ``--resume``."""

from __future__ import annotations

import argparse
from typing import Any

__all__ = ["add_study_arguments", "runner_options"]


def _positive(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {v}")
    return v


def add_study_arguments(parser: argparse.ArgumentParser, *, seeds: bool = True,
                        seeds_help: str | None = None) -> None:
    """Add ``--workers``, ``--ray``, ``--resume`` (and ``--seeds S``) to ``parser``."""
    g = parser.add_argument_group("study runner")
    g.add_argument("--workers", type=_positive, default=None, metavar="K",
                   help="run the tasks on K local worker processes (default 1: in this "
                        "process); with --ray: the CPUs of the local Ray")
    g.add_argument("--ray", nargs="?", const="local", default=None, metavar="ADDRESS",
                   help="run the tasks on Ray: without ADDRESS a local Ray started for the "
                        "run, 'auto' or HOST:PORT a running cluster (needs l4acados[ray])")
    g.add_argument("--resume", action="store_true",
                   help="continue the study recorded in the output folder's tasks.jsonl: "
                        "skip the finished tasks, run the rest (failed ones included)")
    if seeds:
        g.add_argument("--seeds", type=_positive, default=1, metavar="S",
                       help=seeds_help or "repeat every row over S seeds (--seed, --seed+1, "
                                          "...); the table gives mean ± std and a 95%% "
                                          "confidence interval")


def runner_options(args: argparse.Namespace) -> dict[str, Any]:
    """Keyword arguments of :func:`~l4acados.study.run_tasks` from parsed options; exits
    with the install command when ``--ray`` is asked for without Ray."""
    if args.ray is not None:
        from l4acados.errors import OptionalDependencyError
        from l4acados.study.backends import import_ray

        try:
            import_ray()
        except OptionalDependencyError as exc:
            raise SystemExit(str(exc)) from None
    return {"workers": args.workers or 1, "ray": args.ray, "resume": args.resume}
