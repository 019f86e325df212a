"""Failure modes: no bag at start -> fail loudly; a write error mid-run -> ERROR on /diagnostics."""
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.node import Node

from audit_recorder import hashchain
from audit_recorder.node import FAIL_AFTER_ENV
from ros_fixtures import domain, ros_context, start, start_recorder, wait_until


def test_unwritable_output_dir_fails_at_start(tmp_path):
    blocker = tmp_path / "not_a_directory"
    blocker.write_text("a file where the bag's parent should be")
    target = blocker / "bag"
    with domain() as did:
        rec = start_recorder(did, tmp_path, "-p", f"output_dir:={target}")
        try:
            returncode = rec.wait(60)
        finally:
            rec.stop()
    assert returncode != 0
    assert f"FATAL: cannot record to {target}" in rec.log_text()


def test_write_error_turns_diagnostics_error_and_node_stays_up(tmp_path):
    bag = tmp_path / "bag"
    errors = []

    def on_diagnostics(msg):
        errors.extend(s for s in msg.status
                      if s.name == "audit_recorder: recording" and s.level == DiagnosticStatus.ERROR)

    with domain() as did, ros_context(did) as (ctx, executor):
        node = Node("diagnostics_watcher", context=ctx)
        node.create_subscription(DiagnosticArray, "/diagnostics", on_diagnostics, 10)
        executor.add_node(node)
        rec = start_recorder(did, tmp_path, "-r", "__ns:=/plant1", "-p", f"output_dir:={bag}",
                             **{FAIL_AFTER_ENV: "5"})
        talker = None
        try:
            talker = start(["test/helpers/fake_graph.py", "--ros-args", "-r", "__ns:=/plant1",
                            "-p", "count:=100", "-p", "period:=0.02",
                            "-p", f"log:={tmp_path / 'published.json'}"], did, tmp_path, "talker")
            assert wait_until(lambda: bool(errors), 90, spin=executor), rec.log_text()
            assert rec.poll() is None  # alive, and still reporting
            count = len(errors)
            assert wait_until(lambda: len(errors) > count, 30, spin=executor)
        finally:
            result = rec.stop()
            if talker is not None:
                talker.stop()
            node.destroy_node()
    values = {kv.key: kv.value for kv in errors[-1].values}
    assert "injected write failure after 5 messages" in errors[-1].message
    assert values["messages recorded"] == "5" and int(values["messages dropped"]) > 0
    assert result.returncode == 0
    assert hashchain.verify(bag).ok  # what was written before the error is intact and closed
