"""The shape limits any engineer can check (issue #26): no function over 80 lines in
glyco_guard/run/ (the supervisor's code, where the longest units grew), and no Python file over 500
lines outside glyco_guard/experiments/ (the paper's one-off studies). Read with `ast` from the
files git tracks, so a new file is held to them too."""
from __future__ import annotations

import ast
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MAX_FUNCTION_LINES = 80
MAX_FILE_LINES = 500
FUNCTIONS_IN = "glyco_guard/run/"
FILES_EXCEPT = "glyco_guard/experiments/"


def _python_files() -> list[str]:
    """The repository's tracked .py files (relative, '/'-separated); outside git, the tree minus
    hidden folders and virtual environments."""
    try:
        listed = subprocess.run(["git", "ls-files", "-z", "--", "*.py"], cwd=ROOT, check=True,
                                capture_output=True, text=True).stdout.split("\0")
        return sorted(p for p in listed if p and (ROOT / p).is_file())
    except (OSError, subprocess.CalledProcessError):
        return sorted(p.relative_to(ROOT).as_posix() for p in ROOT.rglob("*.py")
                      if not any(part.startswith(".") or part in ("venv", "build")
                                 for part in p.relative_to(ROOT).parts))


def _functions(tree: ast.AST, prefix: str = ""):
    """(qualified name, lines from `def` to its last line) of every function, methods and nested
    functions too."""
    for node in ast.iter_child_nodes(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            name = f"{prefix}{node.name}"
            yield name, node.end_lineno - node.lineno + 1
            yield from _functions(node, f"{name}.")
        elif isinstance(node, ast.ClassDef):
            yield from _functions(node, f"{prefix}{node.name}.")
        else:
            yield from _functions(node, prefix)


def long_functions(path: Path, limit: int = MAX_FUNCTION_LINES) -> list[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    return [f"{name}:{lines}" for name, lines in _functions(tree) if lines > limit]


def test_no_function_over_80_lines_in_glyco_guard_run():
    files = [p for p in _python_files() if p.startswith(FUNCTIONS_IN)]
    assert files, f"no Python files under {FUNCTIONS_IN}"
    over = [f"{p}:{f}" for p in files for f in long_functions(ROOT / p)]
    assert not over, f"functions over {MAX_FUNCTION_LINES} lines (file:function:lines): {over}"


def test_no_file_over_500_lines_outside_experiments():
    files = [p for p in _python_files() if not p.startswith(FILES_EXCEPT)]
    assert len(files) > 50, "the repository's Python files were not found"
    over = [f"{p}:{n}" for p in files
            if (n := len((ROOT / p).read_text().splitlines())) > MAX_FILE_LINES]
    assert not over, f"files over {MAX_FILE_LINES} lines outside {FILES_EXCEPT} (file:lines): {over}"


def test_the_function_check_counts_from_def_to_the_last_line(tmp_path):
    """The check itself can fail: a method and a nested function over the limit are named."""
    body = "\n".join(f"        x{i} = {i}" for i in range(80))     # 80 lines at method depth
    src = tmp_path / "m.py"
    src.write_text(f"class C:\n    def short(self):\n        return 1\n\n    def long(self):\n{body}\n"
                   f"\n\ndef outer():\n    def inner():\n{body}\n    return inner\n")
    found = long_functions(src)
    assert found == ["C.long:81", "outer:83", "outer.inner:81"], found
