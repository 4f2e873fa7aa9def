"""MkDocs hook: the API reference, generated from the package's ``__all__`` lists.

Every public module of ``kbmap_torch`` (no path component starting with ``_``) gets one page,
``api/<module>.md``, listing each name of its ``__all__``:

* an object defined in that module, or in a private module below it (``ik._dls`` belongs to
  ``ik``), or a constant, is rendered there by mkdocstrings (``::: kbmap_torch.ik.GradientIK``);
* an object re-exported from another public module that documents it (``kbmap_torch.KBMapLayer``
  is ``kbmap_torch.layer.KBMapLayer``) is a cross-reference to that page;
* a submodule is a link to its page.

No module path is written by hand, so moving code between modules moves its documentation.
:func:`check` lists the problems that must fail the build: a public name without a docstring
(griffe's view, the one mkdocstrings renders, so constants need an attribute docstring), a name
in ``__all__`` that does not exist. The hook logs each as a warning, which ``mkdocs build
--strict`` turns into a failure; ``tests/test_docs.py`` runs the same check without building.
"""

from __future__ import annotations

import importlib
import inspect
import logging
import pkgutil
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

PACKAGE = "kbmap_torch"
API_DIR = "api"
NAV_TITLE = "API reference"

log = logging.getLogger("mkdocs.hooks.api_reference")


@dataclass(frozen=True)
class Entry:
    """One name of a module's ``__all__`` on that module's page."""

    name: str
    kind: str  # "render" | "link" | "module"
    target: str  # the dotted path rendered, linked or pointed to


def _is_public(modname: str) -> bool:
    return not any(part.startswith("_") for part in modname.split("."))


def public_modules() -> list[str]:
    """The package and its public modules and subpackages, package first, then sorted."""
    pkg = importlib.import_module(PACKAGE)
    names = [
        info.name
        for info in pkgutil.walk_packages(pkg.__path__, PACKAGE + ".")
        if _is_public(info.name)
    ]
    return [PACKAGE, *sorted(names)]


def home_module(modname: str) -> str:
    """The public module that documents objects defined in ``modname``."""
    parts = modname.split(".")
    while len(parts) > 1 and not _is_public(".".join(parts)):
        parts.pop()
    return ".".join(parts)


def _exports(mod: ModuleType) -> list[str]:
    names = getattr(mod, "__all__", None)
    return list(names) if names is not None else []


def entries(modname: str) -> list[Entry]:
    """What ``modname``'s page shows, one entry per name of its ``__all__``, in that order."""
    mod = importlib.import_module(modname)
    out: list[Entry] = []
    for name in _exports(mod):
        if not hasattr(mod, name):
            out.append(Entry(name, "missing", f"{modname}.{name}"))
            continue
        obj = getattr(mod, name)
        if inspect.ismodule(obj):
            out.append(Entry(name, "module", obj.__name__))
            continue
        defined_in = getattr(obj, "__module__", None) if _has_own_module(obj) else None
        home = home_module(defined_in) if defined_in else modname
        if home != modname and home.startswith(PACKAGE) and _exported(home, name, obj):
            out.append(Entry(name, "link", f"{home}.{name}"))
        else:
            out.append(Entry(name, "render", f"{modname}.{name}"))
    return out


def _has_own_module(obj: Any) -> bool:
    return inspect.isclass(obj) or inspect.isfunction(obj) or inspect.isroutine(obj)


def _exported(modname: str, name: str, obj: Any) -> bool:
    try:
        mod = importlib.import_module(modname)
    except ImportError:
        return False
    return name in _exports(mod) and getattr(mod, name, None) is obj


def page_uri(modname: str) -> str:
    """The page of a module, relative to docs_dir."""
    return f"{API_DIR}/{modname}.md"


def page_markdown(modname: str) -> str:
    """The Markdown source of a module's API page."""
    lines = [
        f"# `{modname}`",
        "",
        f"::: {modname}",
        "    options:",
        "      members: false",
        "      show_root_heading: false",
        "      show_root_toc_entry: false",
        "",
    ]
    es = entries(modname)
    links = [e for e in es if e.kind in ("link", "module")]
    if links:
        lines += ["## Re-exported here", "", "| name | documented in |", "|---|---|"]
        for e in links:
            if e.kind == "module":
                lines.append(
                    f"| [`{e.name}`]({e.target}.md) | the module [`{e.target}`]({e.target}.md) |"
                )
            else:
                home = e.target.rsplit(".", 1)[0]
                lines.append(f"| [`{e.name}`][{e.target}] | [`{home}`]({home}.md) |")
        lines.append("")
    for e in es:
        if e.kind == "render":
            lines += [f"::: {e.target}", ""]
    return "\n".join(lines)


def index_markdown(modules: list[str]) -> str:
    """The overview page: every public module with the first line of its docstring."""
    lines = [
        "# API reference",
        "",
        "Generated from the docstrings: every public module of `kbmap_torch` and every name",
        "of its `__all__`. The names most people need are re-exported by the package itself",
        "([`kbmap_torch`](kbmap_torch.md)).",
        "",
        "| module | |",
        "|---|---|",
    ]
    for m in modules:
        doc = (importlib.import_module(m).__doc__ or "").strip().splitlines()
        first = doc[0].replace("|", "\\|") if doc else ""
        lines.append(f"| [`{m}`]({m}.md) | {first} |")
    return "\n".join(lines) + "\n"


def check(modules: list[str] | None = None) -> list[str]:
    """Problems that must fail the docs build (empty when the reference is complete)."""
    import griffe

    modules = public_modules() if modules is None else modules
    root = Path(importlib.import_module(PACKAGE).__file__ or ".").resolve().parents[1]
    loaded = griffe.load(
        PACKAGE, search_paths=[str(root)], resolve_aliases=True, resolve_external=False
    )
    problems: list[str] = []
    rendered: set[str] = set()
    pending_links: list[tuple[str, str]] = []
    for m in modules:
        mod_obj = loaded[m.removeprefix(PACKAGE).lstrip(".")] if m != PACKAGE else loaded
        if not mod_obj.docstring:
            problems.append(f"module {m} has no docstring")
        for e in entries(m):
            if e.kind == "missing":
                problems.append(f"{m}.__all__ names {e.name!r}, which {m} does not define")
            elif e.kind == "render":
                rendered.add(e.target)
                try:
                    obj = loaded[e.target.removeprefix(PACKAGE + ".")]
                    target = obj.final_target if obj.is_alias else obj
                except (KeyError, griffe.AliasResolutionError, griffe.CyclicAliasError) as exc:
                    problems.append(f"{e.target}: griffe cannot resolve it ({exc})")
                    continue
                if not target.docstring or not target.docstring.value.strip():
                    problems.append(
                        f"{e.target} ({target.kind.value}) is public (in {m}.__all__) "
                        "but has no docstring"
                    )
            elif e.kind == "link":
                pending_links.append((m, e.target))
    for m, target in pending_links:
        if target not in rendered:
            problems.append(f"{m} links {target}, which no API page renders")
    return problems


# ---- MkDocs hook events --------------------------------------------------------------------


def on_config(config: Any) -> Any:
    """Replace the nav entry ``API reference`` by the overview and one page per module."""
    modules = public_modules()
    section: list[Any] = [{"Overview": f"{API_DIR}/index.md"}]
    section += [{m: page_uri(m)} for m in modules]
    nav = config["nav"] or []
    for i, item in enumerate(nav):
        if isinstance(item, dict) and NAV_TITLE in item:
            nav[i] = {NAV_TITLE: section}
            break
    else:
        nav.append({NAV_TITLE: section})
    config["nav"] = nav
    return config


def on_files(files: Any, config: Any) -> Any:
    """Add the generated API pages; log every problem of :func:`check` as a warning."""
    from mkdocs.structure.files import File

    modules = public_modules()
    files.append(File.generated(config, f"{API_DIR}/index.md", content=index_markdown(modules)))
    for m in modules:
        files.append(File.generated(config, page_uri(m), content=page_markdown(m)))
    for problem in check(modules):
        log.warning("API reference: %s", problem)
    return files
