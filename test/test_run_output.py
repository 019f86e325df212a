"""`glyco-guard run --out/--force/--domain`: refused before any node starts, one line, exit 2; the
domain the run used is the requested one and is in summary.json."""
import os
import subprocess
import sys

import pytest

from glyco_guard.run.output import (DomainError, OutputDirError, prepare_out, requested_domain)
from ros_fixtures import REPO, domain, run_cli


def glyco_run(*args, env=None):
    return subprocess.run([sys.executable, "-m", "glyco_guard.cli", "run", "--quiet", *args],
                          cwd=REPO, capture_output=True, text=True, timeout=120,
                          env=dict(os.environ, **(env or {})))


def assert_one_line_usage_error(result, *needles):
    assert result.returncode == 64, result.stderr     # EX_USAGE: glyco_ros/exit_codes.py
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in result.stderr, result.stderr
    for needle in needles:
        assert needle in lines[0], lines[0]


@pytest.mark.ros
def test_out_is_a_file(tmp_path):
    f = tmp_path / "x"
    f.write_text("not a folder")
    with pytest.raises(OutputDirError, match=f"^--out {f}: is a file, not a folder$"):
        prepare_out(f)
    assert_one_line_usage_error(glyco_run("--out", str(f)), f"--out {f}: is a file, not a folder")


@pytest.mark.ros
def test_out_unwritable(tmp_path):
    (tmp_path / "file").write_text("")
    under_file = tmp_path / "file" / "run"
    with pytest.raises(OutputDirError, match="cannot write there .Not a directory"):
        prepare_out(under_file)
    assert_one_line_usage_error(glyco_run("--out", str(under_file)), "cannot write there")
    if os.geteuid() == 0:   # root ignores permission bits; /proc refuses everyone
        target = "/proc/glyco_guard_test/run"
    else:
        locked = tmp_path / "locked"
        locked.mkdir(mode=0o500)
        target = str(locked / "run")
    assert_one_line_usage_error(glyco_run("--out", target), f"--out {target}: cannot write there")


@pytest.mark.ros
def test_non_empty_out_is_refused_unless_forced(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    with pytest.raises(OutputDirError, match=r"is not empty \(notes.txt\); choose a new or empty"):
        prepare_out(out)
    assert_one_line_usage_error(glyco_run("--out", str(out)), "is not empty (notes.txt)", "--force")
    (out / "bag").mkdir()
    (out / "summary.json").write_text("{}")
    (out / "margin_adaptor_state.json").write_text("{}")
    (out / "fig3.png").write_text("")
    with pytest.raises(OutputDirError, match=r"already holds a run \(bag, fig3.png, "):
        prepare_out(out)
    prepare_out(out, force=True)   # previous artefacts go, foreign files stay
    assert sorted(p.name for p in out.iterdir()) == ["logs", "notes.txt"]


def test_empty_out_or_only_a_callers_log_is_fine(tmp_path):
    assert (prepare_out(tmp_path / "new" / "run") / "logs").is_dir()
    out = tmp_path / "teed"
    out.mkdir()
    (out / "run.log").write_text("console")
    prepare_out(out)
    assert (out / "run.log").read_text() == "console"


def test_domain_choice():
    assert requested_domain(7, {"ROS_DOMAIN_ID": "9"}) == (7, "--domain")
    assert requested_domain(None, {"ROS_DOMAIN_ID": " 9 "}) == (9, "ROS_DOMAIN_ID")
    assert requested_domain(None, {"ROS_DOMAIN_ID": ""}) == (None, "domain_coordinator")
    assert requested_domain(None, {}) == (None, "domain_coordinator")
    with pytest.raises(DomainError, match=r"^ROS_DOMAIN_ID 'abc': must be an integer in 0..232$"):
        requested_domain(None, {"ROS_DOMAIN_ID": "abc"})
    with pytest.raises(DomainError, match=r"^--domain 300: must be in 0..232$"):
        requested_domain(300, {})


@pytest.mark.ros
def test_bad_domain_is_refused_before_anything_starts(tmp_path):
    result = glyco_run("--out", str(tmp_path / "r"), env={"ROS_DOMAIN_ID": "abc"})
    assert_one_line_usage_error(result, "ROS_DOMAIN_ID 'abc'")
    assert not (tmp_path / "r").exists()


@pytest.mark.ros
def test_run_uses_the_requested_domain(tmp_path):
    """--domain wins over ROS_DOMAIN_ID; the graph really runs there (samples arrive)."""
    with domain() as did, domain() as other:
        s = run_cli(tmp_path / "a", "--scenario", "smoke", "--samples", "20", "--no-record",
                    "--domain", str(did), extra_env={"ROS_DOMAIN_ID": str(other)})
    assert s["ros_domain_id"] == did and s["samples"] == 20, s
    assert f"ROS_DOMAIN_ID={did} (from --domain)" in (tmp_path / "a" / "run.log").read_text()


@pytest.mark.ros
def test_run_honours_ros_domain_id(tmp_path):
    with domain() as did:
        s = run_cli(tmp_path / "b", "--scenario", "smoke", "--samples", "20", "--no-record",
                    extra_env={"ROS_DOMAIN_ID": str(did)})
    assert s["ros_domain_id"] == did and s["samples"] == 20, s
    assert f"ROS_DOMAIN_ID={did} (from ROS_DOMAIN_ID)" in (tmp_path / "b" / "run.log").read_text()
