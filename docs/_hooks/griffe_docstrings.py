"""Griffe extension: the package's docstrings, made readable by mkdocstrings' Google parser.

Two rewrites, both before griffe parses a docstring, neither changing the source:

* Sphinx roles (``:class:`~kbmap_torch.robots.Robot```, ``:func:`fit_exact```) become inline
  code (```Robot```), the text a reader of the source sees; a leading ``~`` keeps only the
  last component, as in Sphinx.
* ``a, b: text`` entries of ``Args``/``Parameters``/``Attributes`` sections are split.

The package's docstrings document related parameters together (``lower, upper: joint
limits ...``), which reads well in the source but which griffe's Google parser takes for one
parameter named ``"lower, upper"`` (and warns: not in the signature). Before parsing, this
rewrites such an entry of an ``Args``/``Parameters``/``Attributes`` section into one entry
per name, each with the whole description, so the rendered reference lists every parameter
and the strict build keeps its check for parameters that really do not exist.
"""

from __future__ import annotations

import re
from typing import Any

import griffe

_SECTION = re.compile(
    r"^(\s*)(Args|Arguments|Parameters|Params|Attributes|Other Parameters|Keyword Args):\s*$"
)
_ROLE = re.compile(r":(?:py:)?(?:mod|class|func|meth|attr|data|obj|exc|const|term):`(~?)([^`]+)`")
_COMBINED = re.compile(r"^(\s*)(\*{0,2}\w+(?:\s*,\s*\*{0,2}\w+)+)\s*(\([^)]*\))?\s*:(\s.*|)$")


def _indent(line: str) -> int:
    return len(line) - len(line.lstrip())


def roles_to_code(text: str) -> str:
    """``:role:`~a.b``` -> ```b```, ``:role:`a.b``` -> ```a.b``` (a leading ``.`` dropped)."""

    def repl(m: re.Match[str]) -> str:
        target = m.group(2).strip()
        if "<" in target and target.endswith(">"):  # :role:`text <target>`
            return f"`{target[: target.index('<')].strip()}`"
        target = target.lstrip(".")
        return f"`{target.rsplit('.', 1)[-1] if m.group(1) else target}`"

    return _ROLE.sub(repl, text)


def split_combined_entries(text: str) -> str:
    """``text`` with every combined ``a, b: ...`` section entry split into ``a: ...``, ``b: ...``."""
    lines = text.split("\n")
    out: list[str] = []
    i = 0
    while i < len(lines):
        line = lines[i]
        out.append(line)
        i += 1
        m = _SECTION.match(line)
        if not m:
            continue
        section_indent = len(m.group(1))
        entry_indent: int | None = None
        while i < len(lines):
            line = lines[i]
            if line.strip() and _indent(line) <= section_indent:
                break  # the section ended
            if line.strip() and entry_indent is None:
                entry_indent = _indent(line)
            c = _COMBINED.match(line) if line.strip() else None
            if c is None or _indent(line) != entry_indent:
                out.append(line)
                i += 1
                continue
            # the entry's continuation lines: deeper than the entry (blank lines inside too)
            j = i + 1
            while j < len(lines) and (not lines[j].strip() or _indent(lines[j]) > entry_indent):
                j += 1
            while j > i + 1 and not lines[j - 1].strip():
                j -= 1
            rest = lines[i + 1 : j]
            kind = f" {c.group(3)}" if c.group(3) else ""
            for name in (n.strip() for n in c.group(2).split(",")):
                out.append(f"{c.group(1)}{name}{kind}:{c.group(4)}")
                out.extend(rest)
            i = j
    return "\n".join(out)


class DocstringCleanup(griffe.Extension):
    """Apply both rewrites to every docstring before griffe parses it."""

    def on_instance(self, *, obj: griffe.Object, **kwargs: Any) -> None:
        """Rewrite ``obj``'s docstring (called once per object as griffe loads it)."""
        if obj.docstring is not None:
            obj.docstring.value = split_combined_entries(roles_to_code(obj.docstring.value))
