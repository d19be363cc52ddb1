"""The API reference covers the public API: every public name, with a docstring.

Public names are read statically with griffe (``docs/_hooks/public_api.py``, what the site's
API pages render): ``__all__`` where a module defines it, else its non-private members
that are not modules or foreign imports, plus the names its ``__getattr__`` imports lazily
(``_LAZY``). ``make docs`` fails on a missing docstring; so does this test, so that a public
name added without one is caught by the suite too.
"""

from __future__ import annotations

import importlib
import inspect
import shutil
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "docs" / "_hooks"))
import public_api  # noqa: E402
import rst_roles  # noqa: E402


def runtime_public_names(module_name: str) -> set[str]:
    """The same rule as ``public_api``, applied to the imported module."""
    mod = importlib.import_module(module_name)
    if hasattr(mod, "__all__"):
        return set(mod.__all__)
    names = {n for n, v in vars(mod).items()
             if not n.startswith("_") and not inspect.ismodule(v)
             and (getattr(v, "__module__", None) or "").startswith("l4acados")}
    return names | set(getattr(mod, "_LAZY", {}))


def test_every_public_name_has_a_docstring():
    missing = public_api.missing_docstrings(public_api.load_package(fresh=True))
    assert not missing, "public names without a docstring:\n" + "\n".join(missing)


@pytest.mark.parametrize("module", list(public_api.API_MODULES))
def test_static_public_names_are_the_importable_ones(module):
    static = {p.name: p for p in public_api.public_names() if p.module == module}
    assert set(static) == runtime_public_names(module)
    mod = importlib.import_module(module)
    pkg = public_api.load_package()
    for name, pub in static.items():
        obj = getattr(mod, name)
        target_module, _, attr = pub.target.rpartition(".")
        if pkg.modules_collection[pub.target].is_attribute:
            # constants and aliases (PyTorchFeatureSelector = FeatureSelector): the same
            # object where the name is defined
            assert getattr(importlib.import_module(target_module), attr) is obj
        else:
            assert f"{obj.__module__}.{obj.__qualname__}" == pub.target


def test_api_pages_render_every_public_name_once():
    names = public_api.public_names()
    rendered: dict[str, str] = {}
    for module, page in public_api.API_MODULES.items():
        text = (REPO / "docs" / page).read_text()
        assert f"<!-- api: {module} -->" in text, f"docs/{page} lacks its API marker"
        body = public_api.api_markdown(module)
        for line in body.splitlines():
            if line.startswith("::: "):
                target = line[4:].strip()
                assert target not in rendered, f"{target} rendered on two pages"
                rendered[target] = module
    assert set(rendered) == {p.target for p in names}
    for p in names:
        if rendered[p.target] != p.module:  # a re-export: listed with a link
            assert f"`{p.public_path}`" in public_api.api_markdown(p.module)


def _copy_src(tmp_path: Path) -> Path:
    src = tmp_path / "src"
    shutil.copytree(REPO / "src" / "l4acados", src / "l4acados",
                    ignore=shutil.ignore_patterns("__pycache__", "*.so", "examples"))
    return src


def test_missing_docstrings_are_found(tmp_path):
    """The check itself, on a copy of the sources with three docstrings gone."""
    src = _copy_src(tmp_path)
    rl = src / "l4acados/controllers/residual_learning_mpc.py"
    text = rl.read_text()
    doc = '        """Fix the initial state to ``x0`` (nx,), solve, and return ``u0`` (nu,)."""\n'
    assert doc in text
    rl.write_text(text.replace(doc, "", 1))
    models = src / "l4acados/models/__init__.py"
    models.write_text(models.read_text() + "\n\ndef new_public_helper():\n    return 1\n")
    study = src / "l4acados/study/__init__.py"
    study.write_text(study.read_text().replace('"run_tasks",', '"run_tasks", "LOG_FILE",')
                     .replace("from l4acados.study.runner import RESULTS_FILE as RESULTS_FILE",
                              "from l4acados.study.runner import RESULTS_FILE as RESULTS_FILE\n"
                              "LOG_FILE = 'study.log'"))
    pkg = public_api.load_package(fresh=True, src=src)
    missing = public_api.missing_docstrings(pkg)
    assert any(m.startswith("l4acados.ResidualLearningMPC.solve_for_x0 ") for m in missing)
    assert any(m.startswith("l4acados.models.new_public_helper ") for m in missing)
    assert any(m.startswith("l4acados.study.LOG_FILE ") for m in missing)
    assert len(missing) == 3, missing


def test_rst_markup_becomes_markdown():
    pkg = public_api.load_package()
    documented = public_api.documented_paths(pkg)
    obj = pkg["controllers.zero_order_gpmpc.ZeroOrderGPMPC"]
    text = ("A :class:`ResidualLearningMPC`, :meth:`~ZeroOrderGPMPC.get_backoffs`, "
            ":mod:`l4acados.transform` and :math:`\\Sigma_k`.\n\n.. math::\n   a = b\n"
            "   + c\n\nSo::\n\n    code\n")
    md = rst_roles.convert(text, obj, documented)
    rl = "l4acados.controllers.residual_learning_mpc.ResidualLearningMPC"
    assert f"[`ResidualLearningMPC`][{rl}]" in md
    assert ("[`get_backoffs`][l4acados.controllers.zero_order_gpmpc.ZeroOrderGPMPC."
            "get_backoffs]") in md
    # a module the API pages do not document: inline code, not a broken cross-reference
    assert "`l4acados.transform`" in md and "[`l4acados.transform`]" not in md
    assert "\\(\\Sigma_k\\)" in md
    assert "\n\n$$\na = b\n+ c\n$$\n\n" in md
    assert "So:\n" in md and "So::" not in md


def test_multi_name_parameters_are_split():
    lines = ["Parameters", "----------", "a, b,", "c:", "    The same.", "d:", "    Other."]
    out = rst_roles._split_multi_names(lines)
    assert out[:9] == ["Parameters", "----------", "a:", "    The same.", "b:",
                       "    The same.", "c:", "    The same.", ""]
    assert out[9:] == ["d:", "    Other."]
