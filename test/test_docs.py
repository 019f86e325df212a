"""The shelves a newcomer reads: README and docs/ stay short, self-contained and linked correctly.

Plain file checks (no process, no ROS): a README line a terminal can show, no path a reader does
not have (a development machine's folders, a sibling checkout), every relative link resolving, and
every committed result in docs/results/ listed in its index with the command that makes it.
"""
from __future__ import annotations

import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "docs" / "results"
LINK = re.compile(r"\]\(([^)\s]+)\)")
# a path only the machine the doc was written on has: its work tree, a sibling checkout, a home
# (`~/name` is a ROS private name or the reader's own home, both fine)
OUTSIDE = re.compile(r"(?<![\w.])(/work/|\.\./shared|/home/\w|/root/|/Users/\w)")


def _docs() -> list[Path]:
    return [REPO / "README.md", *sorted((REPO / "docs").rglob("*.md"))]


def test_readme_lines_at_most_200():
    long = [(n, len(line)) for n, line in
            enumerate((REPO / "README.md").read_text(encoding="utf-8").splitlines(), 1) if len(line) > 200]
    assert not long, f"README.md lines over 200 characters (line, length): {long}"


def test_docs_point_inside_the_repository():
    found = [f"{p.relative_to(REPO)}:{n}: {m.group(0)}"
             for p in _docs()
             for n, line in enumerate(p.read_text(encoding="utf-8").splitlines(), 1)
             for m in OUTSIDE.finditer(line)]
    assert not found, "docs name paths outside the repository:\n" + "\n".join(found)


def test_relative_links_resolve():
    broken = []
    for p in _docs():
        for target in LINK.findall(p.read_text(encoding="utf-8")):
            if re.match(r"[a-z]+:", target) or target.startswith("#"):
                continue  # a URL or an anchor in the same file
            if not (p.parent / target.split("#")[0]).exists():
                broken.append(f"{p.relative_to(REPO)} -> {target}")
    assert not broken, "links to files that do not exist:\n" + "\n".join(broken)


def test_every_committed_result_is_indexed():
    index = (RESULTS / "README.md").read_text(encoding="utf-8")
    files = [p.relative_to(RESULTS).as_posix() for p in RESULTS.rglob("*")
             if p.is_file() and p.name != "README.md"]
    assert files, "docs/results/ holds no result"
    missing = [f for f in files if f not in index and f.rsplit(".", 1)[0] not in index]
    assert not missing, f"results not in docs/results/README.md: {missing}"
    # results live in one folder per bench: nothing left loose in docs/
    loose = [p.name for p in (REPO / "docs").iterdir() if p.suffix in (".json", ".png")]
    assert not loose, f"results outside docs/results/<bench>/: {loose}"
