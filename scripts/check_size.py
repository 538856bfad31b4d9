"""Size rules of ARCHITECTURE.md: no module over 400 lines, no function over 60 (data tables aside).

A module's count is its physical lines; a function's count runs from its `def` line to its last line,
its docstring included. Module-level assignments (data tables) count toward the module only.
Usage: python scripts/check_size.py [PATH ...]  (default: the project's Python folders)
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

MAX_MODULE_LINES = 400
MAX_FUNCTION_LINES = 60
FOLDERS = ("datasets4d", "annotators", "loaders", "trainers", "benchmarks", "tests", "scripts")


def problems(path: Path) -> list[str]:
    """The size rules a file breaks, one line each."""
    text = path.read_text()
    out = []
    n = len(text.splitlines())
    if n > MAX_MODULE_LINES:
        out.append(f"{path}: {n} lines (at most {MAX_MODULE_LINES})")
    for node in ast.walk(ast.parse(text, str(path))):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            first = min([node.lineno] + [d.lineno for d in node.decorator_list])
            length = node.end_lineno - first + 1
            if length > MAX_FUNCTION_LINES:
                limit = f"(at most {MAX_FUNCTION_LINES})"
                out.append(f"{path}:{node.lineno}: function {node.name} is {length} lines {limit}")
    return out


def main(argv: list[str]) -> int:
    """Check every .py file under the given paths; exit 1 when any rule is broken."""
    roots = [Path(a) for a in argv] or [Path(f) for f in FOLDERS if Path(f).exists()]
    files = sorted(p for r in roots for p in ([r] if r.is_file() else r.rglob("*.py")))
    found = [line for f in files for line in problems(f)]
    for line in found:
        print(line)
    return 1 if found else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
