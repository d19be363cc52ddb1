"""``l4acados`` command line: demos, examples and benchmarks.

Each command lives in its own module exposing ``main(argv: list[str] | None) -> int``;
modules are imported only when their command runs. Around every command:

- logging goes to stderr: warnings, and the progress records of ``l4acados.progress``
  (e.g. "building the OCP solver ..." before a first build);
- acados' C output is captured (:mod:`l4acados._output`) and summed up in one line at the
  end ("acados reported 20 failed QPs (status 3: 20)"); ``--verbose`` (or
  ``L4ACADOS_VERBOSE=1``) lets it through as acados prints it;
- an error (a solver failure, bad input, a missing dependency) ends the command with one
  line on stderr saying what failed and what to try, and exit status 1; ``--debug`` shows
  the traceback instead.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import logging
import os
import sys
import traceback
from collections.abc import Iterator

#: command -> (module[:function], one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("l4acados.examples.race_car.simulate",
             "the main demo: `race --demo` (representative Table I rows, plots)"),
    "pendulum": ("l4acados.examples.pendulum.demo", "cart-pole: a residual corrects a wrong mass"),
    "race": ("l4acados.examples.race_car.simulate", "MPCC race car with zoGPMPC (Table I)"),
    "lane-change": ("l4acados.examples.lane_change.simulate", "ISO 3888-1 double lane change"),
    "batch-montecarlo": ("l4acados.examples.montecarlo.study",
                         "64 cart-poles in closed loop with one batched controller"),
    "learned-terminal-cost": ("l4acados.examples.learned_terminal_cost.main",
                              "cart-pole swing-up: short horizon + learned value function"),
    "learned-constraint": ("l4acados.examples.learned_constraint.main",
                           "keep-out disc learned by a GP: zoGPMPC with its variance or not"),
    "bench nn": ("l4acados.examples.nn_benchmark.benchmark", "NN residual vs L4CasADi (Fig. 2)"),
    "info": ("l4acados.info", "versions and locations of acados, casadi, torch, ... (--json)"),
    "cache": ("l4acados.info:cache_main", "the solver build cache: `cache clear`, `cache info`"),
}
#: other spellings accepted for a command
ALIASES = {"bench-nn": "bench nn"}
GLOBAL_OPTIONS = {
    "--verbose": "let acados' C output through as it prints it (as L4ACADOS_VERBOSE=1)",
    "--debug": "on an error, show the traceback (and l4acados' debug log)",
}

logger = logging.getLogger("l4acados.cli")


def _usage() -> str:
    lines = ["usage: l4acados [--verbose] [--debug] COMMAND [options]", "", "commands:"]
    lines += [f"  {name:<17} {help_}" for name, (_, help_) in COMMANDS.items()]
    lines += ["", "options (before or after COMMAND):"]
    lines += [f"  {opt:<17} {help_}" for opt, help_ in GLOBAL_OPTIONS.items()]
    lines += ["", "`l4acados COMMAND --help` shows the options of a command."]
    return "\n".join(lines)


def _bench_usage() -> str:
    lines = ["usage: l4acados bench NAME [options]", "", "benchmarks:"]
    lines += [f"  {name[6:]:<8} {help_}" for name, (_, help_) in COMMANDS.items()
              if name.startswith("bench ")]
    lines += ["", "`l4acados bench NAME --help` shows its options; the other benchmarks are "
              "scripts: python benchmarks/bench_*.py"]
    return "\n".join(lines)


class _Formatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        text = record.getMessage()
        if record.levelno >= logging.WARNING:
            return f"{record.levelname.lower()}: {text}"
        return text


def _setup_logging(debug: bool) -> None:
    root = logging.getLogger()
    if not root.handlers:
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(_Formatter())
        root.addHandler(handler)
        root.setLevel(logging.WARNING)
    logging.getLogger("l4acados.progress").setLevel(logging.INFO)
    if debug:
        logging.getLogger("l4acados").setLevel(logging.DEBUG)


@contextlib.contextmanager
def _prog_renamed(old: str, new: str) -> Iterator[None]:
    """Usage and error lines of the parser ``old`` say ``new`` (``demo`` runs ``race``)."""
    init = argparse.ArgumentParser.__init__

    def patched(self, *args, **kwargs):
        init(self, *args, **kwargs)
        if self.prog == old:
            self.prog = new

    argparse.ArgumentParser.__init__ = patched  # type: ignore[method-assign]
    try:
        yield
    finally:
        argparse.ArgumentParser.__init__ = init  # type: ignore[method-assign]


def _one_line(text: str) -> str:
    lines = [ln.strip() for ln in str(text).strip().splitlines() if ln.strip()]
    if not lines:
        return ""
    more = f" [... {len(lines) - 1} more lines with --debug]" if len(lines) > 1 else ""
    return lines[0] + more


def explain(exc: BaseException) -> str:
    """One line: what failed and what to try (what a command prints for ``exc``)."""
    from l4acados import errors as e

    msg = _one_line(str(exc)) or type(exc).__name__
    if isinstance(exc, e.SolverError):
        return (f"the solver failed: {msg}. Try fewer or shorter steps, looser bounds or "
                "softer constraints; --verbose shows acados' own messages, --debug the "
                "traceback")
    if isinstance(exc, e.BuildError):
        return (f"building a solver failed: {msg}. Try `l4acados cache clear` and check the "
                "C compiler and acados (`l4acados info`); --debug shows everything")
    if isinstance(exc, e.AcadosNotFoundError | e.OptionalDependencyError):
        return f"not installed or not usable: {msg} (`l4acados info` says what is in use)"
    if isinstance(exc, e.L4acadosError | ValueError | TypeError):
        return f"bad input: {msg} (--debug shows the traceback)"
    if isinstance(exc, OSError):
        return f"{type(exc).__name__}: {msg} (--debug shows the traceback)"
    return (f"unexpected {type(exc).__name__}: {msg}. This may be a bug: rerun with --debug "
            "and report the traceback with `l4acados info --json`")


def _split_global(argv: list[str]) -> tuple[list[str], bool, bool]:
    """Remove ``--verbose`` / ``--debug`` (accepted anywhere before a ``--``)."""
    rest, verbose, debug = [], False, False
    for i, arg in enumerate(argv):
        if arg == "--":
            rest += argv[i:]
            break
        if arg == "--verbose":
            verbose = True
        elif arg == "--debug":
            debug = True
        else:
            rest.append(arg)
    return rest, verbose, debug


def main(argv: list[str] | None = None) -> int:
    argv, verbose, debug = _split_global(list(sys.argv[1:] if argv is None else argv))
    if not argv or argv[0] in ("-h", "--help"):
        sys.stdout.write(_usage() + "\n")
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name == "bench":
        if not rest or rest[0] in ("-h", "--help"):
            sys.stdout.write(_bench_usage() + "\n")
            return 0 if rest else 2
        name, rest = f"bench {rest[0]}", rest[1:]
    name = ALIASES.get(name, name)
    if name not in COMMANDS:
        sys.stderr.write(f"unknown command {name!r}\n\n{_usage()}\n")
        return 2
    from l4acados import _output

    was_verbose, env_before = _output.verbose(), os.environ.get("L4ACADOS_VERBOSE")
    if verbose:
        os.environ["L4ACADOS_VERBOSE"] = "1"  # also for worker processes
        _output.set_verbose(True)
    _setup_logging(debug)
    module_name, _, func = COMMANDS[name][0].partition(":")
    renamed = contextlib.nullcontext()
    if name == "demo":
        rest = ["--demo", *rest]
        renamed = _prog_renamed("l4acados race", "l4acados demo")
    try:
        module = importlib.import_module(module_name)
        with renamed:
            return int(getattr(module, func or "main")(rest) or 0)
    except KeyboardInterrupt:
        sys.stderr.write(f"l4acados {name}: interrupted\n")
        return 130
    except Exception as exc:
        if debug:
            traceback.print_exc()
        sys.stderr.write(f"l4acados {name}: error: {explain(exc)}\n")
        return 1
    finally:
        _output.log_summary(logger)
        if verbose:  # as before (main() may run again in this process, e.g. in tests)
            _output.set_verbose(was_verbose)
            if env_before is None:
                os.environ.pop("L4ACADOS_VERBOSE", None)
            else:
                os.environ["L4ACADOS_VERBOSE"] = env_before


if __name__ == "__main__":
    raise SystemExit(main())
