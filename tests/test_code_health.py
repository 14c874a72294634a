"""Issue 18's structural limits on ``src/``: no function longer than 120 lines (a god function is
split into named phases; ruff's PLR0915 caps statements, this caps what formatting spreads out)."""

from __future__ import annotations

import ast
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src"
MAX_FUNCTION_LINES = 120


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
