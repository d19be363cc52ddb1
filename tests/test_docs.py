"""The guide's code runs: every fenced code block of ``docs/*.md`` is executed or marked.

Each guide page is a tutorial: its ``python`` blocks run in order, in one namespace, in a
fresh interpreter whose working directory is an empty temporary folder, against the acados
in use (the PyPI build, or ``ACADOS_SOURCE_DIR``), with the test build cache
(``L4ACADOS_CACHE_DIR``, as ``conftest.py`` sets it), so later runs reuse the solvers.

A block that is not meant to run says so in an HTML comment on the line before its fence
(invisible on the site):

- ``<!-- docs-test: fragment -->``: python that only makes sense inside something else
  (an API sketch with ``...``);
- ``<!-- docs-test: command -->``: a terminal command that installs software or runs for
  minutes (``make test``, ``pip install``, a Ray cluster), shown, not run;
- ``<!-- docs-test: output -->``: what a command prints;
- ``<!-- docs-test: shell -->``: a terminal command that *is* run (bash, same folder, after
  the page's python blocks), e.g. ``l4acados info``;
- ``<!-- docs-test: file NAME -->``: python written to ``NAME`` in the page's folder
  before the page runs (a module of the user's own, e.g. for worker processes).

Every other block must be ``python`` and runs; an unmarked block in another language fails
:func:`test_every_block_runs_or_is_marked`. After a page ran, its folder may hold only the
files it wrote on purpose (``file`` blocks, ``outputs/``): nothing of l4acados' builds.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import textwrap
from dataclasses import asdict, dataclass
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DOCS = REPO / "docs"
#: the guide pages (the API pages under docs/api/ are generated and hold no code)
PAGES = sorted(DOCS.glob("*.md"))
MARKERS = ("fragment", "command", "output", "shell", "file")
FENCE = re.compile(r"^(?P<indent>[ \t]*)(?P<fence>`{3,}|~{3,})\s*(?P<info>[^`]*?)\s*$")
MARK = re.compile(r"^\s*<!--\s*docs-test:\s*(?P<what>[\w-]+)(?:\s+(?P<arg>\S+))?\s*-->\s*$")
#: what a page may leave in its folder besides its ``file`` blocks
ALLOWED_OUTPUTS = {"outputs"}


@dataclass(frozen=True)
class Block:
    """One fenced block of a page: where it is, its language, its marker, its code."""

    page: str
    line: int  # 1-based line of the first code line
    lang: str
    marker: str | None
    arg: str | None
    code: str


def parse_blocks(path: Path) -> list[Block]:
    """Every fenced block of ``path``, with the ``docs-test`` marker of the line before it."""
    lines = path.read_text().splitlines()
    blocks: list[Block] = []
    i = 0
    while i < len(lines):
        m = FENCE.match(lines[i])
        if not m:
            i += 1
            continue
        fence, indent = m.group("fence"), m.group("indent")
        lang = m.group("info").split()[0].strip("{.}") if m.group("info") else ""
        j = i - 1
        while j >= 0 and not lines[j].strip():
            j -= 1
        mark = MARK.match(lines[j]) if j >= 0 else None
        body, k = [], i + 1
        while k < len(lines) and not (lines[k].strip().startswith(fence)
                                      and lines[k].strip().strip(fence[0]) == ""):
            body.append(lines[k][len(indent):] if lines[k].startswith(indent) else lines[k])
            k += 1
        if k == len(lines):
            raise AssertionError(f"{path.name}:{i + 1}: fence {fence} is never closed")
        blocks.append(Block(path.name, i + 2, lang, mark.group("what") if mark else None,
                            mark.group("arg") if mark else None, "\n".join(body) + "\n"))
        i = k + 1
    return blocks


def problems(blocks: list[Block]) -> list[str]:
    """What is wrong with the blocks' languages and markers (empty: every block is fine)."""
    out = []
    for b in blocks:
        where = f"{b.page}:{b.line - 1}"
        if not b.lang:
            out.append(f"{where}: a fence without a language")
        if b.marker is not None and b.marker not in MARKERS:
            out.append(f"{where}: unknown marker {b.marker!r} (one of {MARKERS})")
        elif b.marker is None and b.lang != "python":
            out.append(f"{where}: a {b.lang or 'plain'} block without a docs-test marker: mark "
                       f"it command / output / shell, or make it python")
        elif b.marker in ("fragment", "file") and b.lang != "python":
            out.append(f"{where}: marker {b.marker} on a {b.lang} block")
        elif b.marker == "file" and not b.arg:
            out.append(f"{where}: docs-test: file needs the file name")
        elif b.marker == "shell" and b.lang not in ("bash", "sh", "console"):
            out.append(f"{where}: marker shell on a {b.lang} block")
    return out


def runnable(page: Path) -> bool:
    return any(b.marker in (None, "shell") for b in parse_blocks(page))


# the child process: runs one page's blocks; line numbers of tracebacks are the page's
_RUNNER = textwrap.dedent("""
    import json, sys, runpy
    blocks = json.load(open(sys.argv[1]))
    ns = {"__name__": "__main__"}
    sys.path.insert(0, ".")
    for b in blocks:
        if b["marker"] is None:
            code = compile("\\n" * (b["line"] - 1) + b["code"], b["page"], "exec")
            exec(code, ns)
    print("DOCS-PAGE-OK")
""")


def run_page(page: Path, workdir: Path) -> subprocess.CompletedProcess:
    """Run ``page`` in ``workdir`` (empty): its ``file`` blocks, python blocks, shell blocks."""
    blocks = parse_blocks(page)
    for b in blocks:
        if b.marker == "file":
            (workdir / b.arg).write_text(b.code)
    spec = workdir.parent / f"{workdir.name}-blocks.json"
    spec.write_text(json.dumps([asdict(b) for b in blocks]))
    env = dict(os.environ)
    env["MPLBACKEND"] = "Agg"
    env["PATH"] = str(Path(sys.executable).parent) + os.pathsep + env.get("PATH", "")
    env["PYTHONPATH"] = os.pathsep.join([str(REPO / "src"), env.get("PYTHONPATH", "")])
    proc = subprocess.run([sys.executable, "-c", _RUNNER, str(spec)], cwd=workdir, env=env,
                          capture_output=True, text=True, timeout=900)
    if proc.returncode != 0 or "DOCS-PAGE-OK" not in proc.stdout:
        return proc
    for b in blocks:
        if b.marker == "shell":
            sh = subprocess.run(["bash", "-euo", "pipefail", "-c", b.code], cwd=workdir,
                                env=env, capture_output=True, text=True, timeout=300)
            if sh.returncode != 0:
                sh.stderr = f"{b.page}:{b.line} (shell block)\n{sh.stderr}"
                return sh
    return proc


def test_pages_exist():
    names = {p.name for p in PAGES}
    for name in ("index.md", "getting-started.md", "concepts.md", "models.md",
                 "zero-order-gpmpc.md", "batch.md", "studies.md", "own-acados.md",
                 "performance.md", "troubleshooting.md", "changelog.md"):
        assert name in names, f"docs/{name} is missing"


def test_every_block_runs_or_is_marked():
    found = [p for page in PAGES for p in problems(parse_blocks(page))]
    assert not found, "\n".join(found)


def test_marker_check_catches_unmarked_blocks(tmp_path):
    """The check itself: an unmarked bash block and an unknown marker are reported."""
    page = tmp_path / "p.md"
    page.write_text("text\n\n```bash\nmake test\n```\n\n<!-- docs-test: skip -->\n"
                    "```python\nx = 1\n```\n\n<!-- docs-test: fragment -->\n```python\n...\n"
                    "```\n\n```python\ny = 2\n```\n")
    blocks = parse_blocks(page)
    assert [(b.lang, b.marker, b.line) for b in blocks] == [
        ("bash", None, 4), ("python", "skip", 9), ("python", "fragment", 14),
        ("python", None, 18)]
    found = problems(blocks)
    assert len(found) == 2 and "bash block without" in found[0] and "unknown" in found[1]


def test_a_failing_block_fails_its_page(tmp_path):
    """A page whose python raises is reported with the page's own line number."""
    page = tmp_path / "broken.md"
    page.write_text("# t\n\n```python\nx = 1\n```\n\n```python\nassert x == 2, 'wrong'\n```\n")
    work = tmp_path / "work"
    work.mkdir()
    proc = run_page(page, work)
    assert proc.returncode != 0
    assert 'File "broken.md", line 8' in proc.stderr and "wrong" in proc.stderr


@pytest.mark.parametrize("page", [p for p in PAGES if runnable(p)], ids=lambda p: p.stem)
def test_page_runs(page, tmp_path, cache_dir):
    work = tmp_path / "cwd"
    work.mkdir()
    proc = run_page(page, work)
    assert proc.returncode == 0, (
        f"docs/{page.name} failed:\n--- stdout\n{proc.stdout[-4000:]}\n"
        f"--- stderr\n{proc.stderr[-8000:]}")
    written = {b.arg for b in parse_blocks(page) if b.marker == "file"}
    left = sorted(p.name for p in work.iterdir()
                  if p.name not in written | ALLOWED_OUTPUTS and p.name != "__pycache__")
    assert not left, f"docs/{page.name} left files in its working directory: {left}"
