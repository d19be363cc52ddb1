"""griffe extension: the Sphinx flavour of l4acados' docstrings, rendered as Markdown.

The docstrings are numpy style with reStructuredText inline markup (they are read in the
terminal and by Sphinx-aware tools too). mkdocstrings renders Markdown, so before rendering

- ``:math:`x``` becomes inline maths ``\\(x\\)``, a ``.. math::`` block display maths;
- ``:class:`X```, ``:meth:``, ``:func:``, ``:attr:``, ``:data:``, ``:exc:``, ``:mod:``
  become cross-references when ``X`` (resolved from the docstring's scope) is rendered in
  the API reference, and inline code otherwise (private modules are not documented);
- a free-text ``Attributes: ...`` paragraph becomes a section "Instance attributes";
- ``>>>`` examples become ``pycon`` code blocks, and a paragraph ending in ``::`` a plain
  colon before its literal block.

The docstrings themselves are not changed on disk.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

import griffe

sys.path.insert(0, str(Path(__file__).resolve().parent))
import public_api  # noqa: E402

ROLE = re.compile(r":(class|meth|func|attr|data|mod|exc|obj|math):`([^`]+)`")
MATH_BLOCK = re.compile(r"^(?P<indent>[ \t]*)\.\. math::[ \t]*(?P<first>.*)$")


def _resolve(obj: griffe.Object, target: str) -> str | None:
    """Canonical path of ``target`` as written in ``obj``'s docstring, or ``None``."""
    target = target.strip().lstrip("~").lstrip(".").removesuffix("()")
    first, _, rest = target.partition(".")
    collection = obj.modules_collection
    candidates = []
    if target.startswith(public_api.PACKAGE + "."):
        candidates.append(target)
    scope: griffe.Object | None = obj
    while scope is not None:
        if first in scope.members:
            member = scope.members[first]
            base = member.target_path if member.is_alias else member.path
            candidates.append(f"{base}.{rest}" if rest else base)
        scope = scope.parent
    for cand in candidates:
        resolved = _canonical(collection, cand)
        if resolved is not None:
            return resolved
    return None


def _canonical(collection, path: str) -> str | None:
    parts = path.split(".")
    # the longest prefix griffe knows, then the members below it
    for i in range(len(parts), 0, -1):
        head = ".".join(parts[:i])
        try:
            obj = collection[head]
        except KeyError:
            continue
        if True:
            try:
                for name in parts[i:]:
                    while obj.is_alias:
                        obj = obj.final_target
                    obj = obj.all_members[name] if obj.is_class else obj.members[name]
                while obj.is_alias:
                    obj = obj.final_target
            except (KeyError, griffe.AliasResolutionError, griffe.CyclicAliasError):
                return None
            return obj.path
    return None


def convert(text: str, obj: griffe.Object, documented: set[str]) -> str:
    """The docstring ``text`` of ``obj`` in Markdown (see module docstring)."""

    def role(m: re.Match) -> str:
        kind, body = m.group(1), m.group(2)
        if kind == "math":
            return "\\(" + body + "\\)"
        title = None
        if "<" in body and body.endswith(">"):
            title, body = body[: body.index("<")].strip(), body[body.index("<") + 1 : -1]
        shown = title or (body.lstrip("~").split(".")[-1] if body.startswith("~")
                          else body.lstrip("."))
        path = _resolve(obj, body)
        if path is not None and path in documented:
            return f"[`{shown}`][{path}]"
        return f"`{shown}`"

    out: list[str] = []
    lines = _split_multi_names(text.splitlines())
    i = 0
    while i < len(lines):
        line = lines[i]
        mb = MATH_BLOCK.match(line)
        if mb:
            indent = mb.group("indent")
            body = [mb.group("first")] if mb.group("first").strip() else []
            i += 1
            while i < len(lines) and (not lines[i].strip() or
                                      len(lines[i]) - len(lines[i].lstrip()) > len(indent)):
                body.append(lines[i].strip())
                i += 1
            while body and not body[-1]:
                body.pop()
            out += ["", indent + "$$", *(indent + b for b in body if b), indent + "$$", ""]
            continue
        if line.lstrip().startswith(">>> "):
            indent = line[: len(line) - len(line.lstrip())]
            block = []
            while i < len(lines) and lines[i].strip():
                block.append(lines[i][len(indent):])
                i += 1
            out += ["", indent + "```pycon", *(indent + b for b in block), indent + "```", ""]
            continue
        if line.strip().startswith("Attributes: ") and (not out or not out[-1].strip()):
            # a free-text "Attributes: ..." paragraph after the Parameters section: a section
            # of its own (numpy's "Attributes" header would expect `name : type` items)
            indent = line[: len(line) - len(line.lstrip())]
            out += [indent + "Instance attributes", indent + "-------------------"]
            line = indent + line.strip().removeprefix("Attributes: ")
        if line.rstrip().endswith("::") and not line.strip().startswith(".."):
            line = line.rstrip()[:-1]
        out.append(ROLE.sub(role, line))
        i += 1
    return "\n".join(out)


MULTI = re.compile(r"^(?P<indent>[ \t]*)(?P<names>\w+(?:, *\w+)+):[ \t]*$")


def _split_multi_names(lines: list[str]) -> list[str]:
    """``a, b, c:`` + description (one numpy entry for several parameters, possibly wrapped
    over two lines) -> one entry per name with the same description (griffe would give
    them all the first one's type)."""
    joined: list[str] = []
    for line in lines:
        prev = joined[-1] if joined else ""
        if (prev.rstrip().endswith(",") and re.match(r"^[ \t]*\w+(?:, *\w+)*,$", prev.rstrip())
                and line.rstrip().endswith(":")
                and len(line) - len(line.lstrip()) == len(prev) - len(prev.lstrip())):
            joined[-1] = prev.rstrip() + " " + line.strip()
            continue
        joined.append(line)
    out: list[str] = []
    i = 0
    while i < len(joined):
        m = MULTI.match(joined[i])
        if not m:
            out.append(joined[i])
            i += 1
            continue
        indent = m.group("indent")
        body = []
        i += 1
        while i < len(joined) and (not joined[i].strip() or
                                   len(joined[i]) - len(joined[i].lstrip()) > len(indent)):
            body.append(joined[i])
            i += 1
        while body and not body[-1].strip():
            body.pop()
        for name in re.split(r", *", m.group("names")):
            out += [f"{indent}{name}:", *body]
        if i < len(joined):
            out.append("")
    return out


def module_doc_hosts(pkg: griffe.Module) -> dict[str, str]:
    """Public object path -> defining module whose docstring (its maths) is shown with it.

    The controllers and models keep their maths in the module docstring, which the API
    pages do not render otherwise: it goes with the public objects that refer to it ("see
    module docstring"), else with the first public object of that module.
    """
    by_module: dict[str, list[griffe.Object]] = {}
    for pub in public_api.public_names(pkg):
        obj = pkg.modules_collection[pub.target]
        mod = obj.module
        if mod.path in public_api.API_MODULES or not mod.docstring:
            continue
        if obj not in by_module.setdefault(mod.path, []):
            by_module[mod.path].append(obj)
    hosts = {}
    for mod, objs in by_module.items():
        citing = [o for o in objs if o.docstring and "module docstring" in o.docstring.value]
        for o in citing or [min(objs, key=lambda o: o.lineno or 0)]:
            hosts[o.path] = mod
    return hosts


class RstRoles(griffe.Extension):
    """Rewrite the docstrings of the whole package once it is loaded (see module docstring)."""

    def on_package(self, *, pkg: griffe.Module, loader: griffe.GriffeLoader, **kwargs) -> None:
        if pkg.path != public_api.PACKAGE:
            return
        documented = public_api.documented_paths(pkg)
        hosts = module_doc_hosts(pkg)
        module_docs = {m: pkg.modules_collection[m].docstring.value for m in set(hosts.values())}
        seen: set[int] = set()

        def walk(obj: griffe.Object) -> None:
            if id(obj) in seen:
                return
            seen.add(id(obj))
            if obj.docstring is None:
                text = public_api.docstring_text(obj)
                if text:  # a #: comment, or the docstring of the overridden member
                    obj.docstring = griffe.Docstring(text, parent=obj)
            if obj.docstring is not None:
                text = obj.docstring.value
                if obj.path in hosts:
                    mod = hosts[obj.path]
                    text = re.sub(r"\((see )?(the )?module docstring( for [^)]*)?\)",
                                  "(see *Details* below)", text)
                    body = module_docs[mod]
                    title = f"Details (module {mod})"
                    text += f"\n\n{title}\n{'-' * len(title)}\n{body}\n"
                obj.docstring.value = convert(text, obj, documented)
            for member in obj.members.values():
                if not member.is_alias:
                    walk(member)

        walk(pkg)
