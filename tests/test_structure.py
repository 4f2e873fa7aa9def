"""Structure targets of the package (issue 24), checked from the source with ``ast``.

(a) no module of ``kbmap_torch`` over ``MAX_MODULE_LINES`` lines;
(b) no function or method over ``MAX_FUNCTION_LINES`` lines (``end_lineno - lineno + 1`` of its
    ``def``, docstring included; nested functions count on their own too);
(c) no private name imported across package folders: ``from X import _name`` where ``X`` lies
    in another folder of ``kbmap_torch`` than the importer. Private modules at the package top
    level (``kbmap_torch._batch``) and the modules of a private top-level package
    (``kbmap_torch._ext._rls_kernel``) may be imported from anywhere, but only their
    public-named members; ``scripts/`` and ``examples/`` import nothing private from
    ``kbmap_torch`` at all (no ``_name``, no private module);
(d) no import cycle between ``kbmap_torch`` modules: the graph of every import (inside functions
    too; ``if TYPE_CHECKING:`` blocks count, they are imports a type checker follows).

Each failure names the file, the function (or imported name, or the modules of the cycle) and
the size.

Offenders that are being fixed elsewhere sit in ``KNOWN_EXCEPTIONS`` with their current size: a
new offender fails, so does a listed one that grew, and so does a listed one that is fixed (the
table shrinks with the code: delete its row).
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from functools import cache
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "kbmap_torch"
MAX_MODULE_LINES = 800
MAX_FUNCTION_LINES = 100

# (check, where) -> current size. Checks: "module" (file: lines), "function"
# (file::qualified name: lines), "private-import" (importer file::imported module.name: 1),
# "cycle" (the modules of one import cycle, sorted, " | "-joined: their number).
# Empty since issue 24 landed (every rule holds); a row is an offender being fixed elsewhere,
# deleted when the fix merges. Do not add a row for new code: fix the code.
KNOWN_EXCEPTIONS: dict[tuple[str, str], int] = {}


# ----------------------------------------------------------------------------- the source
def _rel(path: Path) -> str:
    return path.relative_to(ROOT).as_posix()


def _package_files() -> list[Path]:
    return sorted(p for p in PACKAGE.rglob("*.py") if "__pycache__" not in p.parts)


@cache
def _tree(path: Path) -> ast.Module:
    return ast.parse(path.read_text(encoding="utf-8"), filename=str(path))


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


@cache
def _modules() -> dict[str, Path]:
    """Every module of the package by dotted name (compiled extensions by their stub or
    library file)."""
    mods = {_module_name(p): p for p in _package_files()}
    for ext in (*PACKAGE.rglob("*.so"), *PACKAGE.rglob("*.pyd"), *PACKAGE.rglob("*.pyi")):
        name = ext.name.split(".")[0]
        dotted = ".".join((*ext.parent.relative_to(ROOT).parts, name))
        mods.setdefault(dotted, ext)
    return mods


def _folder(module: str) -> Path:
    """The folder a module lies in (a package: its own folder)."""
    path = _modules()[module]
    return path.parent


def _is_private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def _resolve(importer: str, is_package: bool, node: ast.ImportFrom) -> str:
    """The absolute module of ``from <node.module> import ...`` in module ``importer``."""
    if node.level == 0:
        return node.module or ""
    base = importer.split(".")
    if not is_package:
        base = base[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join([*base, *([node.module] if node.module else [])])


def _imports(path: Path) -> Iterator[tuple[str, str | None, int]]:
    """``(module, imported name or None, line)`` for every import in the file (any depth)."""
    importer, is_package = _module_name(path), path.name == "__init__.py"
    for node in ast.walk(_tree(path)):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, None, node.lineno
        elif isinstance(node, ast.ImportFrom):
            target = _resolve(importer, is_package, node)
            for alias in node.names:
                yield target, alias.name, node.lineno


# ----------------------------------------------------------------------------- the checks
def _module_sizes() -> dict[tuple[str, str], int]:
    out = {}
    for path in _package_files():
        n = len(path.read_text(encoding="utf-8").splitlines())
        if n > MAX_MODULE_LINES:
            out[("module", _rel(path))] = n
    return out


def _function_sizes() -> dict[tuple[str, str], int]:
    out: dict[tuple[str, str], int] = {}

    def visit(node: ast.AST, prefix: str, path: Path) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                name = f"{prefix}{child.name}"
                if not isinstance(child, ast.ClassDef):
                    assert child.end_lineno is not None
                    n = child.end_lineno - child.lineno + 1
                    if n > MAX_FUNCTION_LINES:
                        out[("function", f"{_rel(path)}::{name}")] = n
                visit(child, name + ".", path)
            else:
                visit(child, prefix, path)

    for path in _package_files():
        visit(_tree(path), "", path)
    return out


def _private_imports() -> dict[tuple[str, str], int]:
    mods = _modules()
    out: dict[tuple[str, str], int] = {}
    for path in _package_files():
        for target, name, _ in _imports(path):
            if not target.startswith("kbmap_torch") or name is None or not _is_private(name):
                continue
            if target not in mods:
                continue  # not a module of the package (cannot happen for a working import)
            submodule = f"{target}.{name}"
            top_private = target == "kbmap_torch" or _is_private(target.split(".")[1])
            if submodule in mods and top_private:
                continue  # a private module at the top level, or of a private top-level package
            where = mods[submodule] if submodule in mods else None
            folder = where.parent if where is not None and where.name != "__init__.py" else None
            folder = folder if folder is not None else _folder(target)
            if folder != path.parent:
                out[("private-import", f"{_rel(path)}::{submodule}")] = 1
    return out


def _user_private_imports() -> dict[tuple[str, str], int]:
    """Private ``kbmap_torch`` names or modules imported by ``scripts/`` and ``examples/``."""
    out: dict[tuple[str, str], int] = {}
    files = [p for d in ("scripts", "examples") for p in sorted((ROOT / d).rglob("*.py"))]
    for path in files:
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                pairs = [(a.name, None) for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                pairs = [(node.module, a.name) for a in node.names]
            else:
                continue
            for module, name in pairs:
                parts = module.split(".")
                if parts[0] != "kbmap_torch":
                    continue
                if any(_is_private(p) for p in parts) or (name is not None and _is_private(name)):
                    what = module + (f".{name}" if name else "")
                    out[("user-private-import", f"{_rel(path)}::{what}")] = 1
    return out


def _import_graph() -> dict[str, set[str]]:
    mods = _modules()
    graph: dict[str, set[str]] = {m: set() for m in mods}
    for path in _package_files():
        importer = _module_name(path)
        for target, name, _ in _imports(path):
            if name is not None and f"{target}.{name}" in mods:
                target = f"{target}.{name}"  # `from . import module`
            while target and target not in mods:
                target = target.rpartition(".")[0]  # `import a.b.c`: the deepest module
            if target.startswith("kbmap_torch") and target != importer:
                graph[importer].add(target)
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []

    def strong(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                strong(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            strong(v)
    return out


def _cycle_sizes() -> dict[tuple[str, str], int]:
    return {("cycle", " | ".join(c)): len(c) for c in _cycles(_import_graph())}


CHECKS = {
    "module": _module_sizes,
    "function": _function_sizes,
    "private-import": _private_imports,
    "cycle": _cycle_sizes,
    "user-private-import": _user_private_imports,
}
LIMITS = {
    "module": f"{MAX_MODULE_LINES} lines",
    "function": f"{MAX_FUNCTION_LINES} lines",
    "private-import": "no private name across package folders",
    "cycle": "no import cycle",
    "user-private-import": "scripts/ and examples/ import nothing private from kbmap_torch",
}


@pytest.mark.parametrize("check", list(CHECKS))
def test_no_new_offender_and_no_listed_one_grew(check: str) -> None:
    found = CHECKS[check]()
    problems = []
    for key, size in sorted(found.items()):
        known = KNOWN_EXCEPTIONS.get(key)
        if known is None:
            problems.append(f"{key[1]}: {size} (limit: {LIMITS[check]})")
        elif size > known:
            problems.append(f"{key[1]}: {size}, grew from {known} (a known exception)")
    assert not problems, f"{check} check:\n  " + "\n  ".join(problems)


@pytest.mark.parametrize("check", list(CHECKS))
def test_known_exceptions_are_still_offenders(check: str) -> None:
    found = CHECKS[check]()
    fixed = [k[1] for k in KNOWN_EXCEPTIONS if k[0] == check and k not in found]
    assert not fixed, f"fixed, delete from KNOWN_EXCEPTIONS ({check}): {fixed}"


def test_the_checks_catch_what_they_check() -> None:
    # The AST helpers on a synthetic graph and tree (so the checks above cannot pass vacuously).
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []
    src = "def f():\n" + "    x = 1\n" * MAX_FUNCTION_LINES + "    return x\n"
    node = ast.parse(src).body[0]
    assert isinstance(node, ast.FunctionDef) and node.end_lineno == MAX_FUNCTION_LINES + 2
    graph = _import_graph()
    assert "kbmap_torch._backends" in graph["kbmap_torch.layer"]  # relative imports resolve
    assert "kbmap_torch._batch" in graph["kbmap_torch.online"]
    assert "kbmap_torch.layer" in graph["kbmap_torch.online"]  # TYPE_CHECKING imports count
