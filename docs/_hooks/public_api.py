"""The public API of l4acados, read statically with griffe, and its missing docstrings.

Public names of a module ``M`` (one of :data:`API_MODULES`):

- ``M.__all__`` where it is defined;
- otherwise every member whose name does not start with ``_`` and that is neither a module
  nor imported from outside l4acados, plus the keys of ``M._LAZY`` (names that
  ``M.__getattr__`` imports on first access).

A public name is *documented* when it has a docstring; for a public class, every public
method and property it defines (not inherited) needs one too. Instance and class attributes
are described in their class docstring and are not required to have their own.

Used by the mkdocs hook (``make docs`` fails on a missing docstring), by the API pages
(one ``:::`` entry per public name) and by ``tests/test_docs_api.py``.
"""

from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path

import griffe

ROOT = Path(__file__).resolve().parents[2]
SRC = ROOT / "src"
PACKAGE = "l4acados"
#: module -> API page (under docs/), in the order of the reference
API_MODULES = {
    "l4acados": "api/l4acados.md",
    "l4acados.models": "api/models.md",
    "l4acados.study": "api/study.md",
    "l4acados.errors": "api/errors.md",
}


@dataclass(frozen=True)
class PublicName:
    """One public name: ``module.name`` as users write it, and where griffe finds it."""

    module: str
    name: str
    target: str  # canonical path of the object (its definition)

    @property
    def public_path(self) -> str:
        return f"{self.module}.{self.name}"


_PACKAGE_CACHE: dict[str, griffe.Module] = {}


def load_package(*, fresh: bool = False, src: Path | None = None) -> griffe.Module:
    """The l4acados package as griffe reads it from ``src/`` (static analysis only)."""
    src = Path(src or SRC)
    key = str(src)
    if fresh or key not in _PACKAGE_CACHE:
        _PACKAGE_CACHE[key] = griffe.load(PACKAGE, search_paths=[key], allow_inspection=False,
                                          resolve_aliases=True, resolve_external=False)
    return _PACKAGE_CACHE[key]


def _lazy_names(mod: griffe.Module) -> dict[str, str]:
    lazy = mod.members.get("_LAZY")
    if lazy is None or lazy.is_alias or lazy.value is None:
        return {}
    value = ast.literal_eval(str(lazy.value))
    if not isinstance(value, dict):
        raise TypeError(f"{mod.path}._LAZY: expected a dict name -> module, got {value!r}")
    return {str(k): str(v) for k, v in value.items()}


def _target(pkg: griffe.Module, path: str) -> griffe.Object:
    obj = pkg.modules_collection[path]
    while obj.is_alias:
        obj = obj.final_target
    return obj


def public_names(pkg: griffe.Module | None = None) -> list[PublicName]:
    """Every public name of :data:`API_MODULES`, by module (in order), then in the order of
    ``__all__``, else lazy names first and the module's members in source order."""
    pkg = pkg or load_package()
    out: list[PublicName] = []
    for modpath in API_MODULES:
        mod = pkg.modules_collection[modpath]
        lazy = _lazy_names(mod)
        if mod.exports is not None:
            names = [str(n) for n in mod.exports]
        else:
            names = []
            for name, member in mod.members.items():
                if name.startswith("_"):
                    continue
                if member.is_alias and not member.target_path.startswith(PACKAGE + "."):
                    continue  # typing helpers, __future__ features, importlib, ...
                if member.is_module:
                    continue
                names.append(name)
            # the lazily imported names (the controllers, the framework models) first
            names = [n for n in lazy if n not in names] + names
        for name in dict.fromkeys(names):  # definition order, duplicates dropped
            path = f"{lazy[name]}.{name}" if name in lazy and name not in mod.members \
                else f"{modpath}.{name}"
            out.append(PublicName(modpath, name, _target(pkg, path).path))
    return out


def attribute_comment(obj: griffe.Object) -> str:
    """The ``#:`` comment lines right above an attribute (Sphinx' attribute docstrings)."""
    if not obj.is_attribute or obj.lineno is None or obj.filepath is None:
        return ""
    lines = Path(obj.filepath).read_text().splitlines()
    doc: list[str] = []
    i = obj.lineno - 2
    while i >= 0 and lines[i].lstrip().startswith("#:"):
        doc.insert(0, lines[i].lstrip()[2:].strip())
        i -= 1
    return "\n".join(doc).strip()


def inherited_docstring(member: griffe.Object) -> str:
    """The docstring of the member of the same name in the nearest base class, if any."""
    cls = member.parent
    if cls is None or not cls.is_class:
        return ""
    try:
        mro = cls.mro()
    except (ValueError, griffe.AliasResolutionError):
        return ""
    for base in mro:
        other = base.members.get(member.name)
        if other is not None and not other.is_alias and other.docstring is not None \
                and other.docstring.value.strip():
            return other.docstring.value.strip()
    return ""


def docstring_text(obj: griffe.Object) -> str:
    """Own docstring, else a ``#:`` comment (attributes), else the inherited one."""
    own = (obj.docstring.value if obj.docstring else "").strip()
    return own or attribute_comment(obj) or inherited_docstring(obj)


_doc = docstring_text


def required_members(cls: griffe.Class) -> list[griffe.Object]:
    """Public methods and properties a class defines itself."""
    out = []
    for name, member in cls.members.items():
        if name.startswith("_") or member.is_alias:
            continue
        if member.is_function or (member.is_attribute and "property" in member.labels):
            out.append(member)
    return out


def missing_docstrings(pkg: griffe.Module | None = None) -> list[str]:
    """``"l4acados.X.method (defined at path:line)"`` for every public object without one."""
    pkg = pkg or load_package()
    missing = []
    seen: set[str] = set()
    for pub in public_names(pkg):
        obj = _target(pkg, pub.target)
        where = f"{obj.relative_filepath}:{obj.lineno}"
        if not _doc(obj):
            missing.append(f"{pub.public_path} ({where})")
        if obj.is_class and obj.path not in seen:
            seen.add(obj.path)
            for member in required_members(obj):
                if not _doc(member):
                    missing.append(f"{pub.public_path}.{member.name} "
                                   f"({member.relative_filepath}:{member.lineno})")
    return missing


def documented_paths(pkg: griffe.Module | None = None) -> set[str]:
    """Canonical paths the API pages render (public objects and their public members)."""
    pkg = pkg or load_package()
    paths: set[str] = set()
    for pub in public_names(pkg):
        obj = _target(pkg, pub.target)
        paths.add(obj.path)
        if obj.is_class:
            for name in obj.all_members:
                if not name.startswith("_"):
                    paths.add(f"{obj.path}.{name}")
    return paths


def home_module(target: str) -> str:
    """The API module whose page documents ``target``: the longest one its path starts with."""
    homes = [m for m in API_MODULES if target.startswith(m + ".")]
    return max(homes, key=len)


def api_markdown(module: str, pkg: griffe.Module | None = None) -> str:
    """The body of the API page of ``module``: one section per public name.

    A name re-exported from another API module (``l4acados.AcadosStatus`` is
    ``l4acados.errors.AcadosStatus``) is documented once, on its home page, and listed
    with a link on the others.
    """
    pkg = pkg or load_package()
    parts, also = [], []
    for pub in public_names(pkg):
        if pub.module != module:
            continue
        if home_module(pub.target) != module:
            also.append(f"- `{pub.public_path}`: [`{home_module(pub.target)}.{pub.name}`]"
                        f"[{pub.target}]")
            continue
        parts.append(f"::: {pub.target}\n"
                     f"    options:\n"
                     f"      heading: \"{pub.public_path}\"\n"
                     f"      toc_label: \"{pub.name}\"\n")
    if also:
        parts.append("## Re-exported here\n\n" + "\n".join(also) + "\n")
    return "\n".join(parts)
