"""Print l4acados' requirements from pyproject.toml, one per line (for install scripts).

    python scripts/dependencies.py [--all] [--without NAME ...]

``--all`` adds the requirements of every optional extra; ``--without`` leaves out the named
distributions (e.g. the PyPI acados, for an environment that uses acados from source).
"""

from __future__ import annotations

import argparse
import re
import tomllib
from pathlib import Path


def requirements(all_extras: bool, without: set[str]) -> list[str]:
    project = tomllib.loads((Path(__file__).resolve().parents[1] / "pyproject.toml")
                            .read_text())["project"]
    reqs = list(project["dependencies"])
    if all_extras:
        for extra in project.get("optional-dependencies", {}).values():
            reqs += [r for r in extra if not r.startswith("l4acados")]
    out: list[str] = []
    for r in reqs:
        name = re.split(r"[<>=!~\[; ]", r, maxsplit=1)[0].lower()
        if name not in without and r not in out:
            out.append(r)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--all", action="store_true")
    ap.add_argument("--without", nargs="*", default=[])
    args = ap.parse_args()
    print(" ".join(f"'{r}'" if " " in r else r
                   for r in requirements(args.all, {w.lower() for w in args.without})))


if __name__ == "__main__":
    main()
