"""Shape figures of the source tree: the longest functions, ruff's complexity findings, the file tree.

Used for the before/after figures of refactors (issue 14). Reads files only; changes nothing.

    python scripts/code_stats.py [--root src] [--top 10]

Prints the `.py` tree, the `--top` longest functions (lines from `def` to the last line of the body,
decorators excluded), and the count of ruff findings for C901 (complexity > 10), PLR0912 (branches > 12)
and PLR0915 (statements > 50), ruff's default limits. Duplicated blocks come from the workplace tool
`duplicates --repo src --min-lines N`, which is not part of the repo.
"""

from __future__ import annotations

import argparse
import ast
import subprocess
from pathlib import Path


def function_lengths(root: Path) -> list[tuple[int, str]]:
    """Return `(lines, "path:line qualname")` for every function and method under `root`."""
    rows = []

    def visit(node: ast.AST, path: Path, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
                name = f"{prefix}{child.name}"
                if not isinstance(child, ast.ClassDef):
                    rows.append((child.end_lineno - child.lineno + 1, f"{path}:{child.lineno} {name}"))
                visit(child, path, name + ".")

    for path in sorted(root.rglob("*.py")):
        visit(ast.parse(path.read_text(), filename=str(path)), path, "")
    return sorted(rows, reverse=True)


def complexity_findings(root: Path) -> str:
    """Ruff's statistics for the complexity rules (C901, PLR0912, PLR0915) at their default limits."""
    cmd = ["ruff", "check", "--select", "C901,PLR0912,PLR0915", "--statistics", "--no-cache", str(root)]
    return subprocess.run(cmd, capture_output=True, text=True).stdout.strip()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", default="src")
    parser.add_argument("--top", type=int, default=10)
    args = parser.parse_args()
    root = Path(args.root)
    files = sorted(str(p) for p in root.rglob("*.py"))
    print(f"## tree ({len(files)} files)")
    print("\n".join(files))
    print(f"\n## {args.top} longest functions")
    for lines, where in function_lengths(root)[: args.top]:
        print(f"{lines:5d}  {where}")
    stats = complexity_findings(root)
    total = sum(
        int(line.split()[0]) for line in stats.splitlines() if line.split() and line.split()[0].isdigit()
    )
    print(f"\n## complexity findings: {total}")
    print(stats)


if __name__ == "__main__":
    main()
