"""docs/architecture.md is the map of the code: every package (folder) has its row in the Rooms table,
and that row names every module of the package, so a new room or module fails here until it is placed
on the map (no process started: the fast set)."""
import re
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DOC = REPO / "docs" / "architecture.md"
ROOTS = ("glyco_guard", "perfusion_sim", "safety_filter_node", "margin_adaptor_node", "controller_node",
         "audit_recorder", "glyco_ros", "perfusion_model")


def _packages() -> dict[str, list[str]]:
    """'pkg/sub/' -> the module names in it (no __init__), for every package of the repository."""
    out = {}
    for root in ROOTS:
        for init in sorted((REPO / root).rglob("__init__.py")):
            folder = init.parent
            out[folder.relative_to(REPO).as_posix() + "/"] = sorted(
                f.stem for f in folder.glob("*.py") if f.name != "__init__.py")
    return out


def _rows() -> dict[str, str]:
    """The Rooms table: first cell's folder -> the rest of the row."""
    rows = {}
    for line in DOC.read_text().splitlines():
        m = re.match(r"\| `([\w/]+/)` \|(.*)", line)
        if m:
            rows[m.group(1)] = m.group(2)
    return rows


def test_architecture_doc_lists_every_module():
    rows = _rows()
    missing_rooms = sorted(set(_packages()) - set(rows))
    assert not missing_rooms, f"docs/architecture.md has no row for {missing_rooms}"
    missing = {folder: [m for m in modules if not re.search(rf"`{m}(\.py)?`", rows[folder])]
               for folder, modules in _packages().items()}
    missing = {folder: names for folder, names in missing.items() if names}
    assert not missing, f"docs/architecture.md does not name these modules in their room's row: {missing}"


def test_architecture_doc_names_no_room_that_is_gone():
    gone = sorted(folder for folder in _rows() if folder.split("/")[0] in ROOTS and not (REPO / folder).is_dir())
    assert not gone, f"docs/architecture.md has rows for folders that do not exist: {gone}"


def test_the_check_sees_a_module_missing_from_its_row(tmp_path, monkeypatch):
    """The check itself can fail: a room's row without one of its modules is reported."""
    text = DOC.read_text().replace("`supervise` (", "supervise (", 1)
    assert text != DOC.read_text()
    fake = tmp_path / "architecture.md"
    fake.write_text(text)
    monkeypatch.setattr(sys.modules[__name__], "DOC", fake)
    try:
        test_architecture_doc_lists_every_module()
    except AssertionError as exc:
        assert "'glyco_guard/run/': ['supervise']" in str(exc)
    else:
        raise AssertionError("a module missing from its row went unnoticed")
