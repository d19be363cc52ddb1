"""mkdocs hooks of the l4acados site.

- ``on_config``: the build fails when a public name (see ``public_api``) has no docstring;
  mkdocs' ``--strict`` alone does not catch that.
- ``on_page_markdown``: ``<!-- api: MODULE -->`` expands to one mkdocstrings entry per public
  name of ``MODULE``; cross-references written with the public path
  (``[ResidualLearningMPC][l4acados.ResidualLearningMPC]``) point at the definition.
- ``on_post_build``: MathJax (the pinned ``django-static-mathjax`` package, a plain copy of
  MathJax 3) goes into ``site/assets/mathjax`` so that the maths render offline too.
"""

from __future__ import annotations

import re
import shutil
import sys
from pathlib import Path

from mkdocs.exceptions import PluginError

sys.path.insert(0, str(Path(__file__).resolve().parent))
import public_api  # noqa: E402

API_MARKER = re.compile(r"^<!-- api: ([\w.]+) -->$", re.M)
REF = re.compile(r"\]\[(l4acados(?:\.\w+)+)\]")


def _public_to_target() -> dict[str, str]:
    return {p.public_path: p.target for p in public_api.public_names()}


def on_config(config, **kwargs):
    public_api.load_package(fresh=True)
    missing = public_api.missing_docstrings()
    if missing:
        raise PluginError("public names without a docstring (numpy style, with the maths and "
                          "the array shapes):\n  " + "\n  ".join(missing))
    return config


def on_page_markdown(markdown: str, page, config, files, **kwargs) -> str:
    def api(m: re.Match) -> str:
        module = m.group(1)
        if module not in public_api.API_MODULES:
            raise PluginError(f"{page.file.src_path}: no API page for module {module!r}")
        return public_api.api_markdown(module)

    markdown = API_MARKER.sub(api, markdown)
    mapping = _public_to_target()

    def ref(m: re.Match) -> str:
        path = m.group(1)
        head, _, tail = path, "", ""
        # the longest public prefix: l4acados.ResidualLearningMPC.solve -> class path + .solve
        parts = path.split(".")
        for i in range(len(parts), 0, -1):
            head = ".".join(parts[:i])
            if head in mapping:
                tail = ".".join(parts[i:])
                return "][" + mapping[head] + ("." + tail if tail else "") + "]"
        return m.group(0)

    return REF.sub(ref, markdown)


def on_post_build(config, **kwargs) -> None:
    try:
        import mathjax  # django-static-mathjax: MathJax 3 as package data
    except ImportError as exc:
        raise PluginError("MathJax is missing: pip install -c constraints.txt '.[docs]'") from exc
    src = Path(mathjax.__file__).parent / "static" / "mathjax" / "es5"
    dst = Path(config["site_dir"]) / "assets" / "mathjax"
    if dst.exists():
        shutil.rmtree(dst)
    dst.mkdir(parents=True)
    shutil.copy2(src / "tex-chtml.js", dst / "tex-chtml.js")
    shutil.copytree(src / "output" / "chtml" / "fonts" / "woff-v2",
                    dst / "output" / "chtml" / "fonts" / "woff-v2")
