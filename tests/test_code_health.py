"""Structural limits: no function in ``src/`` longer than 120 lines (issue 18: a god function is
split into named phases; ruff's PLR0915 caps statements, this caps what formatting spreads out), no
file in ``src/`` longer than 700 lines and no test module that imports another (issue 31)."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT / "src"
MAX_FUNCTION_LINES = 120
MAX_FILE_LINES = 700


def long_functions(root: Path, limit: int) -> list[str]:
    """``path:line name (N lines)`` of every function or method under ``root`` longer than ``limit``."""
    found = []
    for path in sorted(root.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                length = node.end_lineno - node.lineno + 1
                if length > limit:
                    found.append(f"{path.relative_to(root)}:{node.lineno} {node.name} ({length} lines)")
    return found


def test_no_function_in_src_is_longer_than_120_lines() -> None:
    assert long_functions(SRC, MAX_FUNCTION_LINES) == []


def test_long_functions_counts_decorators_out_and_nested_functions_in(tmp_path: Path) -> None:
    body = "\n".join(f"    x{i} = {i}" for i in range(8))
    (tmp_path / "m.py").write_text(
        f"@staticmethod\ndef short():\n{body}\n\n\nclass A:\n    def method(self):\n"
        f"        def inner():\n            pass\n{body.replace('    ', '        ')}\n"
    )
    assert long_functions(tmp_path, 9) == ["m.py:14 method (11 lines)"]
    assert long_functions(tmp_path, 8) == ["m.py:2 short (9 lines)", "m.py:14 method (11 lines)"]


def long_files(root: Path, limit: int) -> dict[str, int]:
    """``{path relative to root: lines}`` of every ``.py`` file under ``root`` longer than ``limit`` lines."""
    counts = {str(path.relative_to(root)): len(path.read_text().splitlines()) for path in sorted(root.rglob("*.py"))}
    return {path: lines for path, lines in counts.items() if lines > limit}


def test_no_file_in_src_is_longer_than_700_lines() -> None:
    found = long_files(SRC, MAX_FILE_LINES)
    assert not found, (
        f"over {MAX_FILE_LINES} lines: {found}; split the file along its seams into modules of one responsibility each"
    )


def test_long_files_counts_lines_under_the_root(tmp_path: Path) -> None:
    (tmp_path / "pkg").mkdir()
    (tmp_path / "pkg" / "big.py").write_text("x = 1\n" * 5)
    (tmp_path / "small.py").write_text("x = 1\n" * 4)
    assert long_files(tmp_path, 4) == {"pkg/big.py": 5}


def imports_of_test_modules(path: Path) -> list[str]:
    """``path:line module`` of every import in ``path`` (at any depth, inside functions too) of a test
    module or of ``conftest``, in either style: ``from test_x import ...``, ``from tests.test_x import
    ...``, ``import conftest``. Shared builders belong in ``tests/helpers/`` instead."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            modules = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            modules = [node.module]
        else:
            continue
        for module in modules:
            parts = module.split(".")
            name = parts[1] if parts[0] == "tests" and len(parts) > 1 else parts[0]
            if name == "conftest" or name.startswith("test_"):
                found.append(f"{path}:{node.lineno} {module}")
    return found


def test_no_test_module_imports_another_test_module() -> None:
    """Nor ``conftest``; this holds for the helpers, the benchmarks and the docs' scripts too."""
    files = [*sorted((ROOT / "tests").rglob("*.py")), *sorted((ROOT / "benchmarks").rglob("*.py")),
             *sorted((ROOT / "docs").rglob("*.py"))]
    found = [hit for path in files for hit in imports_of_test_modules(path)]
    assert found == [], "import shared builders from tests/helpers/ (move them there), not from a test module"


def test_imports_of_test_modules_finds_both_styles_and_lazy_imports(tmp_path: Path) -> None:
    path = tmp_path / "test_a.py"
    path.write_text(
        "import numpy\nfrom helpers.ar_runs import make_run\nfrom test_b import x\n\n\n"
        "def f():\n    from tests.test_c import y\n    import conftest\n    from testing import z\n"
    )
    assert imports_of_test_modules(path) == [f"{path}:3 test_b", f"{path}:7 tests.test_c", f"{path}:8 conftest"]
