"""SROS2 on the PyPI wheels behaves as docs/security.md says: there is no DDS Security to turn on.

Fast DDS in ros-rmw-fastrtps-cpp 8.4.3 is built without -DSECURITY=ON. Asking for security with a
keystore fails node creation loudly, whatever the strategy; asking for it without one either fails
(Enforce) or — the trap — runs in the clear (Permissive, the default, and any misspelling of the
variables), talking to unsecured nodes. If a later wheel ships the plugins, these tests fail and
docs/security.md must be rewritten. Real processes, real DDS (loopback, own domain).
"""
import sys

import pytest
from rclpy.node import Node
from std_msgs.msg import Float64

from ros_fixtures import HELPERS, child_env, domain, ros_context, wait_until

PROBE = str(HELPERS / "security_probe.py")
NO_PLUGINS = "This Fast DDS version doesn't have the security libraries"


def _keystore(root, with_files=True):
    """A keystore with the root enclave `/` holding the six files rmw_fastrtps asks for (their
    content does not matter here: the wheels stop before reading them)."""
    enclave = root / "enclaves"
    enclave.mkdir(parents=True)
    if with_files:
        for name in ("identity_ca.cert.pem", "cert.pem", "key.pem", "permissions_ca.cert.pem",
                     "governance.p7s", "permissions.p7s"):
            (enclave / name).write_text("placeholder\n")
    return root


def _probe(tmp_path, did, **env):
    import subprocess
    e = child_env(did, tmp_path / "ros_log")
    for k in [k for k in e if k.startswith("ROS_SECURITY_")]:
        del e[k]
    e.update(env)
    r = subprocess.run([sys.executable, PROBE], env=e, capture_output=True, text=True, timeout=120)
    return r.returncode, r.stdout + r.stderr


@pytest.mark.parametrize("strategy", ["Enforce", "Permissive"])
def test_security_with_a_keystore_fails_loudly_the_plugins_are_missing(tmp_path, strategy):
    ks = _keystore(tmp_path / "keystore")
    with domain() as did:
        code, out = _probe(tmp_path, did, ROS_SECURITY_ENABLE="true", ROS_SECURITY_STRATEGY=strategy,
                           ROS_SECURITY_KEYSTORE=str(ks))
    assert code == 3 and NO_PLUGINS in out, out
    assert "-DSECURITY=ON" in out, out


def test_enforce_without_a_keystore_fails(tmp_path):
    with domain() as did:
        code, out = _probe(tmp_path, did, ROS_SECURITY_ENABLE="true", ROS_SECURITY_STRATEGY="Enforce")
        assert code == 3 and "failed to initialize rcl" in out, out
        code, out = _probe(tmp_path, did, ROS_SECURITY_ENABLE="true", ROS_SECURITY_STRATEGY="Enforce",
                           ROS_SECURITY_KEYSTORE=str(tmp_path / "missing"))
        assert code == 3 and "SECURITY ERROR" in out and "does not exist" in out, out


@pytest.mark.parametrize("env", [
    {"ROS_SECURITY_ENABLE": "true"},                                         # default: Permissive
    {"ROS_SECURITY_ENABLE": "true", "ROS_SECURITY_STRATEGY": "Permissive"},
    {"ROS_SECURITY_ENABLE": "true", "ROS_SECURITY_STRATEGY": "enforce"},    # lower case = Permissive
    {"ROS_SECURITY_ENABLE": "TRUE", "ROS_SECURITY_STRATEGY": "Enforce"},    # only "true" counts
], ids=["enable-only", "permissive", "enforce-lowercase", "ENABLE-uppercase"])
@pytest.mark.ros
def test_security_asked_for_without_a_keystore_runs_in_the_clear(tmp_path, env):
    """The trap: no error, no warning, and an unsecured node hears every message."""
    with domain() as did, ros_context(did) as (ctx, executor):
        import subprocess
        e = child_env(did, tmp_path / "ros_log")
        for k in [k for k in e if k.startswith("ROS_SECURITY_")]:
            del e[k]
        e.update(env, PUBLISH="1")
        probe = subprocess.Popen([sys.executable, PROBE], env=e, stdout=subprocess.PIPE,
                                 stderr=subprocess.STDOUT, text=True)
        got = []
        node = Node("unsecured_listener", context=ctx)
        node.create_subscription(Float64, "/security_probe", lambda m: got.append(m.data), 10)
        executor.add_node(node)
        try:
            heard = wait_until(lambda: (executor.spin_once(timeout_sec=0.05), bool(got))[1], 60)
        finally:
            probe.terminate()
            out = probe.communicate(timeout=30)[0]
            node.destroy_node()
    assert "NODE_OK" in out and "Found security directory" not in out, out
    assert heard and got[0] == 42.0, out


def test_an_empty_audit_key_is_refused_not_silently_unverifiable(tmp_path):
    """Before: an empty key file gave a 'sha256' chain header over HMAC digests (never verifiable)."""
    from audit_recorder.bag_writer import BagWriter
    with pytest.raises(ValueError, match="empty HMAC key"):
        BagWriter(tmp_path / "bag", hmac_key=b"")


@pytest.mark.ros
def test_recorder_with_an_empty_key_file_exits_saying_why(tmp_path):
    from ros_fixtures import start_recorder
    key = tmp_path / "audit.key"
    key.write_bytes(b"\n")
    with domain() as did:
        rec = start_recorder(did, tmp_path, "-p", f"output_dir:={tmp_path / 'bag'}",
                             "-p", f"hmac_key_file:={key}")
        code = rec.wait(60)
        rec.stop()
    assert code == 1 and "FATAL" in rec.log_text() and "empty HMAC key" in rec.log_text(), \
        rec.log_text()[-2000:]
