#!/usr/bin/env python3
"""What the solver builds of a test run cost: counts and seconds per kind and interface.

    python scripts/build_stats.py [CACHE] [--since EPOCH_SECONDS] [--top K]

Reads the markers (``l4acados_build.json``) of ``CACHE/solvers/*`` (default
``.cache/test-solvers``, the suite's cache); ``--since`` counts only the entries whose marker
was written at or after that time (``.ci/run`` passes the start of each suite). Plain
standard library: runs with any Python.
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("cache", nargs="?", default=".cache/test-solvers", type=Path)
    ap.add_argument("--since", type=float, default=0.0)
    ap.add_argument("--top", type=int, default=8)
    args = ap.parse_args(argv)
    rows = []
    for marker in sorted((args.cache / "solvers").glob("*/l4acados_build.json")):
        if marker.stat().st_mtime < args.since:
            continue
        try:
            meta = json.loads(marker.read_text())
        except (OSError, ValueError):
            continue
        iface = "cython" if meta.get("use_cython") else "ctypes"
        rows.append((float(meta.get("seconds", 0.0)), meta.get("kind", "?"), iface,
                     marker.parent.name))
    groups: dict[tuple[str, str], list[float]] = defaultdict(list)
    for row in rows:
        groups[(row[1], row[2])].append(row[0])
    total = sum(sec for sec, *_ in rows)
    print(f"build-stats: {len(rows)} builds, {total:.0f} s of build time in {args.cache}")
    for (kind, iface), secs in sorted(groups.items()):
        print(f"  {kind:3s} {iface:6s} {len(secs):4d} builds {sum(secs):7.0f} s "
              f"(median {sorted(secs)[len(secs) // 2]:.1f} s)")
    for sec, *_, name in sorted(rows, reverse=True)[:args.top]:
        print(f"  {sec:6.1f} s  {name}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
