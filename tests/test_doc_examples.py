"""The code examples of the docstrings and of the docs run as part of the suite (issue 31), so that a
renamed function or a changed result cannot leave a wrong example behind.

- Docstrings of ``src/arthrosplat``: every module whose source holds ``>>>`` is imported and its
  examples run with :mod:`doctest` (``DocTestFinder``). A module without ``>>>`` has no example for
  doctest to find, so the others are not imported (some pull in torch or numba for nothing).
  ``# doctest: +SKIP`` marks an example that cannot run here (a file it writes, a model it needs).
- ``docs/*.md`` and ``README.md``: a fenced ``python`` block that holds ``>>>`` runs as a doctest; a
  block whose info string says ``runnable`` (```` ```python runnable ````) runs as a script, in an
  empty working folder. Any other ``python`` block is a sketch (names it does not define, inputs it
  does not have): it must still compile, and every name it imports from ``arthrosplat`` must exist.
"""

from __future__ import annotations

import ast
import doctest
import importlib
import importlib.util
import re
import textwrap
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "src" / "arthrosplat"
DOCS = [*sorted((ROOT / "docs").glob("*.md")), ROOT / "README.md"]
FLAGS = doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE


def modules_with_examples(package: Path = PACKAGE) -> list[str]:
    """Dotted names of the modules under ``package`` whose source holds a ``>>>`` prompt."""
    names = []
    for path in sorted(package.rglob("*.py")):
        if ">>>" in path.read_text():
            parts = path.relative_to(package.parent).with_suffix("").parts
            names.append(".".join(parts[:-1] if parts[-1] == "__init__" else parts))
    return names


@dataclass(frozen=True)
class CodeBlock:
    """A fenced code block of a Markdown file: its language, the rest of its info string, where it
    starts (the line after the fence, 1-based) and its text, dedented."""

    path: Path
    line: int
    language: str
    info: str
    text: str

    @property
    def name(self) -> str:
        return f"{self.path.relative_to(ROOT) if self.path.is_relative_to(ROOT) else self.path}:{self.line}"


FENCE = re.compile(r"^(?P<indent>[ \t]*)(?P<fence>`{3,}|~{3,})(?P<language>[\w+-]*)[ \t]*(?P<info>.*)$")


def code_blocks(path: Path) -> list[CodeBlock]:
    """Every fenced code block of the Markdown file ``path`` (also indented ones, in list items)."""
    blocks, lines, i = [], path.read_text().splitlines(), 0
    while i < len(lines):
        opening = FENCE.match(lines[i])
        if opening is None:
            i += 1
            continue
        fence, body, j = opening["fence"], [], i + 1
        while j < len(lines) and lines[j].strip() != fence:
            body.append(lines[j])
            j += 1
        blocks.append(CodeBlock(path, i + 2, opening["language"].lower(), opening["info"].strip(),
                                textwrap.dedent("\n".join(body)) + "\n"))
        i = j + 1
    return blocks


def python_blocks() -> list[CodeBlock]:
    return [block for path in DOCS for block in code_blocks(path) if block.language in ("python", "py", "pycon")]


def run_doctest(test: doctest.DocTest) -> tuple[int, str]:
    """Run one doctest; its failure count and the runner's report."""
    report: list[str] = []
    runner = doctest.DocTestRunner(optionflags=FLAGS)
    runner.run(test, out=report.append)
    return runner.failures, "".join(report)


@pytest.mark.parametrize("module", modules_with_examples())
def test_docstring_examples_run(module: str) -> None:
    tests = [t for t in doctest.DocTestFinder(exclude_empty=True).find(importlib.import_module(module)) if t.examples]
    assert tests, f"{module} holds '>>>' but doctest finds no example in its docstrings"
    for test in tests:
        failures, report = run_doctest(test)
        assert failures == 0, report


def arthrosplat_imports(source: str) -> list[tuple[str, str | None]]:
    """``(module, name)`` of every ``from arthrosplat... import name`` (``name`` None for ``import
    arthrosplat...``) in ``source``."""
    found: list[tuple[str, str | None]] = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.ImportFrom) and node.level == 0 and (node.module or "").split(".")[0] == "arthrosplat":
            found += [(node.module, alias.name) for alias in node.names]
        elif isinstance(node, ast.Import):
            found += [(alias.name, None) for alias in node.names if alias.name.split(".")[0] == "arthrosplat"]
    return found


@pytest.mark.parametrize("block", python_blocks(), ids=lambda block: block.name)
def test_docs_examples_run_or_at_least_import(block: CodeBlock, tmp_path: Path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    if ">>>" in block.text:
        test = doctest.DocTestParser().get_doctest(block.text, {}, block.name, str(block.path), block.line - 1)
        failures, report = run_doctest(test)
        assert failures == 0, report
        return
    code = compile(block.text, block.name, "exec")        # a sketch must still be Python
    if "runnable" in block.info.split():
        exec(code, {"__name__": "__doc_example__"})
        return
    for module, name in arthrosplat_imports(block.text):
        imported = importlib.import_module(module)
        assert name is None or name == "*" or hasattr(imported, name) or importlib.util.find_spec(
            f"{module}.{name}") is not None, f"{block.name}: {module} has no {name}"


def test_code_blocks_reads_indented_fences_info_strings_and_doctests(tmp_path: Path) -> None:
    page = tmp_path / "page.md"
    page.write_text(
        "# Title\n\n```sh\nmake test\n```\n\n- a list item:\n\n"
        "  ```python runnable\n  x = 1\n  assert x == 1\n  ```\n\n"
        "```python\n>>> 1 + 1\n2\n```\n"
    )
    blocks = code_blocks(page)
    assert [(b.line, b.language, b.info) for b in blocks] == [(4, "sh", ""), (10, "python", "runnable"),
                                                               (15, "python", "")]
    assert blocks[1].text == "x = 1\nassert x == 1\n"
    test = doctest.DocTestParser().get_doctest(blocks[2].text, {}, blocks[2].name, str(page), blocks[2].line - 1)
    assert run_doctest(test)[0] == 0 and len(test.examples) == 1
    wrong = doctest.DocTestParser().get_doctest(">>> 1 + 1\n3\n", {}, "wrong", "wrong.md", 0)
    assert run_doctest(wrong)[0] == 1


def test_arthrosplat_imports_of_a_sketch() -> None:
    source = "import numpy\nimport arthrosplat.io\nfrom arthrosplat.phantom import PhantomConfig, generate\n"
    assert arthrosplat_imports(source) == [("arthrosplat.io", None), ("arthrosplat.phantom", "PhantomConfig"),
                                           ("arthrosplat.phantom", "generate")]
