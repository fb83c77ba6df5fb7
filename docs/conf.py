"""Sphinx configuration of the flockenv documentation (furo theme, MyST Markdown, autodoc).

Build (the ``docs`` extra installs what it needs; no torch, SB3 or Ray):

    pip install -e ".[docs]" && sphinx-build -W -b html docs docs/_build/html
"""

from __future__ import annotations

import os
import re
import sys

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), ".."))
sys.path.insert(0, ROOT)  # the packages from the checkout, also where the docs venv did not install them
os.environ.setdefault("MPLBACKEND", "Agg")

import flockenv  # noqa: E402

project = "flockenv"
author = "the flockenv authors"
copyright = "the flockenv authors"
release = version = flockenv.__version__

extensions = [
    "myst_parser",
    "sphinx.ext.autodoc",
    "sphinx.ext.autosummary",
    "sphinx.ext.mathjax",
    "sphinx.ext.viewcode",
    "sphinx-mathjax-offline",  # MathJax 3 shipped with the site: equations render without a CDN
]
source_suffix = {".md": "markdown", ".rst": "restructuredtext"}
root_doc = "index"
exclude_patterns = ["_build", "Thumbs.db", ".DS_Store"]
templates_path: list[str] = []

# --- MyST: $...$ and $$...$$ math, amsmath environments, anchors for the headings of every page -------------------
myst_enable_extensions = ["dollarmath", "amsmath", "colon_fence", "deflist"]
myst_heading_anchors = 3
myst_dmath_double_inline = True

# --- theme ---------------------------------------------------------------------------------------------------------
html_theme = "furo"
html_title = f"flockenv {release}"
html_static_path: list[str] = []
html_theme_options = {"navigation_with_keys": True}
pygments_style = "sphinx"
highlight_language = "text"  # the docstrings' "::" blocks are formulas and commands; code fences name their language
pygments_dark_style = "monokai"

# --- API reference from the docstrings ----------------------------------------------------------------------------
# Importing the modules must not need the optional extras: the learning code's torch, SB3 and Ray are mocked.
autodoc_mock_imports = ["torch", "stable_baselines3", "ray", "supersuit", "casadi", "tensorboard", "imageio",
                        "imageio_ffmpeg", "moviepy", "torchrl", "tensordict", "benchmarl"]
autodoc_default_options = {"members": True, "show-inheritance": True, "member-order": "bysource"}
autodoc_typehints = "signature"
autodoc_preserve_defaults = True
autosummary_generate = False  # the pages in api/ are written by hand, one per module
add_module_names = False
python_maximum_signature_line_length = 100

# --- docstrings: rST roles with a few Markdown constructs ----------------------------------------------------------
# The env classes' docstrings follow the Gymnasium/PettingZoo convention of "## Description" headings and Markdown
# tables (| a | b |, a row whose first cell is empty continues the row above); the rest is reStructuredText.
# The hook below turns the headings into rubrics and the tables into list-tables before docutils reads them.

_HEADING = re.compile(r"^(\s*)#{2,4}\s+(\S.*?)\s*#*\s*$")
_TABLE_ROW = re.compile(r"^(\s*)\|.*\|\s*$")
_SEPARATOR = re.compile(r"^\s*\|(\s*:?-{3,}:?\s*\|)+\s*$")
_LITERAL = re.compile(r"(``.+?``)")


def _cells(line: str) -> list[str]:
    body = line.strip()[1:-1]
    return [cell.strip().replace("\\|", "|") for cell in re.split(r"(?<!\\)\|", body)]


def _escape(text: str) -> str:
    """Inline text of a cell: asterisks outside ``literals`` are literal (``**options`` is not emphasis)."""
    parts = _LITERAL.split(text)
    return "".join(p if i % 2 else p.replace("*", r"\*") for i, p in enumerate(parts))


def _list_table(rows: list[str], indent: str) -> list[str]:
    header, body = _cells(rows[0]), [_cells(r) for r in rows[2:]]
    width = len(header)
    merged: list[list[str]] = []
    for cells in body:
        cells = (cells + [""] * width)[:width]
        if merged and not cells[0]:  # continuation of the row above
            merged[-1] = [" ".join(x for x in (a, b) if x) for a, b in zip(merged[-1], cells, strict=True)]
        else:
            merged.append(cells)
    out = [indent + ".. list-table::", indent + "   :header-rows: 1", ""]
    for cells in [header, *merged]:
        for k, cell in enumerate(cells):
            out.append(indent + ("   * - " if k == 0 else "     - ") + (_escape(cell) or r"\ "))
    out.append("")
    return out


def markdown_to_rst(lines: list[str]) -> list[str]:
    """The docstring ``lines`` with Markdown headings as rubrics and Markdown tables as list-tables."""
    out: list[str] = []
    i = 0
    while i < len(lines):
        line = lines[i]
        heading = _HEADING.match(line)
        if heading and not line.lstrip().startswith(">>>"):
            if out and out[-1].strip():
                out.append("")
            out += [f"{heading.group(1)}.. rubric:: {heading.group(2)}", ""]
            i += 1
            while i < len(lines) and not lines[i].strip():
                i += 1
            continue
        if _TABLE_ROW.match(line) and i + 1 < len(lines) and _SEPARATOR.match(lines[i + 1]):
            j = i + 2
            while j < len(lines) and _TABLE_ROW.match(lines[j]):
                j += 1
            if out and out[-1].strip():
                out.append("")
            out += _list_table(lines[i:j], _TABLE_ROW.match(line).group(1))
            i = j
            if i < len(lines) and lines[i].strip():
                out.append("")
            continue
        out.append(line)
        i += 1
    return out


_INLINE_CODE = re.compile(r"(``.+?``|(?::[\w:.-]+:)?`[^`]+`_{0,2})")
_MARKUP_START = re.compile(r"^\s*([-*+]\s|\d+[.)]\s|#\.\s|\.\.\s|:[^:]+:|>>>|\|)")


def _indent(line: str) -> int:
    return len(line) - len(line.lstrip())


def plain_text_to_rst(lines: list[str]) -> list[str]:
    """Plain-text habits of the docstrings made safe for docutils: ``|x|`` (a norm, not a substitution) and an
    indented block of formulas after a plain paragraph (a literal block, not a block quote)."""
    out: list[str] = []
    literal_indent: int | None = None  # inside a literal block opened by "::" at this indentation
    doctest = False
    for k, line in enumerate(lines):
        stripped = line.strip()
        if literal_indent is not None:
            if stripped and _indent(line) <= literal_indent:
                literal_indent = None
            else:
                out.append(line)
                continue
        if doctest:
            if stripped:
                out.append(line)
                continue
            doctest = False
        if stripped.startswith(">>>"):
            doctest = True
            out.append(line)
            continue
        if stripped and k >= 2 and not lines[k - 1].strip():
            prev = next((p for p in reversed(lines[:k - 1]) if p.strip()), None)
            if (prev is not None and _indent(line) >= _indent(prev) + 4 and not prev.rstrip().endswith("::")
                    and not _MARKUP_START.match(prev) and not _MARKUP_START.match(line)):
                out += [" " * _indent(prev) + "::", ""]  # a literal block: the formulas keep their alignment
                literal_indent = _indent(prev)
                out.append(line)
                continue
        if stripped.endswith("::") and not stripped.startswith(".. "):
            literal_indent = _indent(line)
        if "|" in line and not stripped.startswith(".. "):
            parts = _INLINE_CODE.split(line)
            line = "".join(p if i % 2 else re.sub(r"(?<!\\)\|", r"\\|", p) for i, p in enumerate(parts))
        out.append(line)
    return out


def _process_docstring(app, what, name, obj, options, lines):  # noqa: ARG001 (Sphinx's signature)
    lines[:] = plain_text_to_rst(markdown_to_rst(lines))


def _process_signature(app, what, name, obj, options, signature, return_annotation):  # noqa: ARG001
    """A class deriving from a mocked one (SB3's ``VecEnv``) shows the mock's ``(*args, **kwargs)``: show its own
    ``__init__``'s signature instead."""
    if what == "class" and signature == "(*args: Any, **kwargs: Any)" and "__init__" in vars(obj):
        from sphinx.util.inspect import signature as inspect_signature
        from sphinx.util.inspect import stringify_signature

        sig = inspect_signature(obj.__init__, bound_method=True, type_aliases=app.config.autodoc_type_aliases)
        return stringify_signature(sig, show_return_annotation=False), return_annotation
    return None


def setup(app):
    app.connect("autodoc-process-docstring", _process_docstring)
    app.connect("autodoc-process-signature", _process_signature)
