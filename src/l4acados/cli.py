"""``l4acados`` command line: demos, examples and benchmarks.

Each sub-command lives in its own module exposing ``main(argv: list[str] | None) -> int``;
modules are imported only when their command runs.
"""

from __future__ import annotations

import importlib
import sys

COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("l4acados.examples.race_car.simulate",
             "the main demo: `race --demo` (representative Table I rows, plots)"),
    "pendulum": ("l4acados.examples.pendulum.demo", "cart-pole: a residual corrects a wrong mass"),
    "race": ("l4acados.examples.race_car.simulate", "MPCC race car with zoGPMPC (Table I)"),
    "lane-change": ("l4acados.examples.lane_change.simulate", "ISO 3888-1 double lane change"),
    "bench-nn": ("l4acados.examples.nn_benchmark.benchmark", "NN residual vs L4CasADi (Fig. 2)"),
    "info": ("l4acados.info", "versions and locations of acados, casadi, torch, ... (--json)"),
    "cache": ("l4acados.info:cache_main", "the solver build cache: `cache clear`, `cache info`"),
    "batch-montecarlo": ("l4acados.examples.montecarlo.study",
                         "64 cart-poles in closed loop with one batched controller"),
    "learned-terminal-cost": ("l4acados.examples.learned_terminal_cost.main",
                              "cart-pole swing-up: short horizon + learned value function"),
}


def _usage() -> str:
    lines = ["usage: l4acados COMMAND [options]", "", "commands:"]
    lines += [f"  {name:<12} {help_}" for name, (_, help_) in COMMANDS.items()]
    lines += ["", "`l4acados COMMAND --help` shows the options of a command."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:2] == ["bench", "nn"]:
        argv = ["bench-nn", *argv[2:]]
    if not argv or argv[0] in ("-h", "--help"):
        sys.stdout.write(_usage() + "\n")
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        sys.stderr.write(f"unknown command {name!r}\n\n{_usage()}\n")
        return 2
    module_name, _, func = COMMANDS[name][0].partition(":")
    module = importlib.import_module(module_name)
    if name == "demo":
        rest = ["--demo", *rest]
    return int(getattr(module, func or "main")(rest) or 0)


if __name__ == "__main__":
    raise SystemExit(main())
