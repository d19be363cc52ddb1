"""``make docs-check``: render the built site in headless Chromium and check what it shows.

For each main page (served over HTTP from ``site/``, as a browser sees it; fonts are not
loaded from ``file://``) Chromium writes

- ``<out>/<page>.png``: a screenshot of the rendered page (look at them);
- ``<out>/<page>.html``: the DOM after JavaScript ran (``--dump-dom``),

and the checks are:

- **navigation**: the page has Material's primary navigation with every entry of
  ``mkdocs.yml``'s ``nav`` (titles and links), and the page title;
- **maths**: on the pages that have maths, every ``arithmatex`` element was typeset by MathJax
  (an ``mjx-container`` inside, no TeX left as text), no TeX error (``mjx-merror``), and the
  MathJax fonts were fetched (``MathJax_Main-Regular.woff``: without them the formulas are
  blank boxes);
- **API page** of ``ResidualLearningMPC``: its heading, signature, parameter table and the
  entries of its main methods;
- **screenshots**: a PNG of the expected size that is not blank.

Exit status 1 and the failed checks when one fails; ``<out>/report.md`` lists every check.

    python docs/_tools/check_site.py [--site site] [--out site-check] [--chromium chromium]
"""

from __future__ import annotations

import argparse
import functools
import http.server
import re
import shutil
import subprocess
import sys
import threading
from html.parser import HTMLParser
from pathlib import Path
from urllib.parse import urljoin

import yaml

ROOT = Path(__file__).resolve().parents[2]
MATH_PAGES = {"index", "getting-started", "concepts", "models", "zero-order-gpmpc", "batch",
              "api/l4acados"}
RLMPC = "l4acados.controllers.residual_learning_mpc.ResidualLearningMPC"
WIDTH, HEIGHT = 1280, 2400


def nav_entries(mkdocs_yml: Path) -> list[tuple[str, str]]:
    """``(title, page path)`` of every page in ``nav`` (sections flattened)."""

    class Loader(yaml.SafeLoader):
        pass

    # mkdocs.yml may hold !!python/name tags (not ours, but be safe): read them as strings
    Loader.add_multi_constructor("", lambda loader, suffix, node: None)
    cfg = yaml.load(mkdocs_yml.read_text(), Loader=Loader)
    out: list[tuple[str, str]] = []

    def walk(items):
        for item in items:
            for title, value in item.items():
                if isinstance(value, list):
                    walk(value)
                else:
                    out.append((title, value))

    walk(cfg["nav"])
    return out


class _Requests(http.server.SimpleHTTPRequestHandler):
    seen: list[str] = []

    def log_message(self, format, *args):  # noqa: A002 - the base class' name
        pass

    def do_GET(self):  # noqa: N802 - the base class' name
        type(self).seen.append(self.path)
        super().do_GET()


def serve(site: Path) -> tuple[http.server.ThreadingHTTPServer, str]:
    handler = functools.partial(_Requests, directory=str(site))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    return server, f"http://127.0.0.1:{server.server_address[1]}/"


def chromium(binary: str, url: str, *args: str, timeout: float = 90) -> str:
    cmd = [binary, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
           "--no-first-run", "--disable-extensions", f"--window-size={WIDTH},{HEIGHT}",
           "--virtual-time-budget=15000", *args, url]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    if proc.returncode != 0:
        raise RuntimeError(f"chromium failed ({proc.returncode}) on {url}:\n{proc.stderr[-2000:]}")
    return proc.stdout


class _Dom(HTMLParser):
    """Just enough of the DOM: ids, nav links, arithmatex contents, merror, headings."""

    def __init__(self):
        super().__init__()
        self.ids: set[str] = set()
        self.nav_links: list[tuple[str, str]] = []
        self._in_nav = 0
        self._link: str | None = None
        self._text: list[str] = []
        self.math: list[dict] = []
        self._math_depth = 0
        self.merror = 0
        self.title = ""
        self._in_title = False
        self._stack: list[str] = []

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        self._stack.append(tag)
        if "id" in a and a["id"]:
            self.ids.add(a["id"])
        cls = a.get("class", "") or ""
        if tag == "nav" and "md-nav--primary" in cls:
            self._in_nav = len(self._stack)
        if self._in_nav and tag == "a" and "href" in a:
            self._link, self._text = a["href"], []
        if "arithmatex" in cls.split():
            self.math.append({"typeset": False, "text": ""})
            self._math_depth = len(self._stack)
        if self._math_depth and tag == "mjx-container":
            self.math[-1]["typeset"] = True
        if tag.startswith("mjx-merror"):
            self.merror += 1
        if tag == "title":
            self._in_title = True

    def handle_endtag(self, tag):
        if self._in_nav and tag == "a" and self._link is not None:
            self.nav_links.append((" ".join("".join(self._text).split()), self._link))
            self._link = None
        if self._stack:
            if self._in_nav == len(self._stack):
                self._in_nav = 0
            if self._math_depth == len(self._stack):
                self._math_depth = 0
            self._stack.pop()
        if tag == "title":
            self._in_title = False

    def handle_data(self, data):
        if self._link is not None:
            self._text.append(data)
        if self._math_depth and self.math:
            self.math[-1]["text"] += data
        if self._in_title:
            self.title += data


def page_url(path: str) -> str:
    """``concepts.md`` -> ``concepts/``, ``index.md`` -> ````, ``api/x.md`` -> ``api/x/``."""
    stem = path.removesuffix(".md")
    return "" if stem == "index" else stem + "/"


def blank(png: Path) -> str | None:
    """Why the screenshot is unusable, or ``None``."""
    from PIL import Image, ImageStat

    with Image.open(png) as im:
        if im.size != (WIDTH, HEIGHT):
            return f"size {im.size}, expected {(WIDTH, HEIGHT)}"
        stat = ImageStat.Stat(im.convert("L"))
        if stat.stddev[0] < 10:
            return f"almost uniform (grey-level std {stat.stddev[0]:.1f})"
    return None


def check_page(name: str, url: str, dom: _Dom, nav: list[tuple[str, str]], html: str,
               base: str) -> list[str]:
    errors = []
    links = {(t, urljoin(url, h).split("#")[0]) for t, h in dom.nav_links}
    for title, path in nav:
        want = base + page_url(path)
        if not any(t == title for t, _ in links):
            errors.append(f"navigation: entry {title!r} missing")
        elif (title, want) not in links:
            errors.append(f"navigation: entry {title!r} does not link to {want}")
    if "l4acados" not in dom.title:
        errors.append(f"title {dom.title!r} does not name the site")
    if name in MATH_PAGES:
        if not dom.math:
            errors.append("maths: no arithmatex element on a page with maths")
        raw = [m["text"][:60] for m in dom.math if not m["typeset"]]
        if raw:
            errors.append(f"maths: {len(raw)} of {len(dom.math)} formulas not typeset, e.g. "
                          f"{raw[0]!r}")
        if dom.merror:
            errors.append(f"maths: {dom.merror} TeX errors (mjx-merror) on the page")
    if name == "api/l4acados":
        if RLMPC not in dom.ids:
            errors.append(f"API: no entry with id {RLMPC}")
        for method in ("solve", "solve_for_x0", "preparation", "feedback", "get_stats",
                       "options_set", "get_solution"):
            if f"{RLMPC}.{method}" not in dom.ids:
                errors.append(f"API: ResidualLearningMPC.{method} has no entry")
        i = html.find(f'id="{RLMPC}"')
        section = html[i:i + 60000] if i >= 0 else ""
        for needle in ("l4acados.ResidualLearningMPC", "residual_model", "linearization",
                       "Parameters", "nominal_sensitivities", "doc-signature"):
            if needle not in section:
                errors.append(f"API: ResidualLearningMPC's entry lacks {needle!r}")
    return errors


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--site", type=Path, default=ROOT / "site")
    ap.add_argument("--out", type=Path, default=ROOT / "site-check")
    ap.add_argument("--chromium", default=shutil.which("chromium") or "chromium")
    ap.add_argument("--pages", nargs="+", default=None,
                    help="only these pages (e.g. concepts.md api/l4acados.md); default: all")
    args = ap.parse_args(argv)
    if not (args.site / "index.html").exists():
        print(f"docs-check: {args.site}/index.html missing: run `make docs` first",
              file=sys.stderr)
        return 2
    if shutil.which(args.chromium) is None and not Path(args.chromium).exists():
        print("docs-check: chromium not found (Debian: apt-get install -y chromium)",
              file=sys.stderr)
        return 2
    if args.out.exists():
        shutil.rmtree(args.out)
    args.out.mkdir(parents=True)
    nav = nav_entries(ROOT / "mkdocs.yml")
    server, base = serve(args.site)
    report, failed = [], 0
    try:
        for _title, path in nav:
            if args.pages and path not in args.pages:
                continue
            name = path.removesuffix(".md")
            url = base + page_url(path)
            stem = name.replace("/", "-")
            png = args.out / f"{stem}.png"
            _Requests.seen.clear()
            html = chromium(args.chromium, url, "--dump-dom", f"--screenshot={png}")
            fetched = list(_Requests.seen)
            (args.out / f"{stem}.html").write_text(html)
            dom = _Dom()
            dom.feed(html)
            errors = check_page(name, url, dom, nav, html, base)
            if name in MATH_PAGES and not any(re.search(r"MathJax_Main-Regular\.woff", p)
                                              for p in fetched):
                errors.append("maths: the MathJax fonts were not fetched (formulas blank)")
            if not png.exists():
                errors.append("screenshot: not written")
            elif (why := blank(png)) is not None:
                errors.append(f"screenshot: {why}")
            n_math = len(dom.math)
            status = "FAIL" if errors else "ok"
            failed += bool(errors)
            report.append(f"- {status} `{path}` ({len(dom.nav_links)} nav links, {n_math} "
                          f"formulas) -> `{png.name}`" + "".join(f"\n    - {e}" for e in errors))
            print(report[-1])
    finally:
        server.shutdown()
    (args.out / "report.md").write_text("# docs-check\n\n" + "\n".join(report) + "\n")
    print(f"docs-check: {len(report) - failed} of {len(report)} pages pass; screenshots in "
          f"{args.out}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
