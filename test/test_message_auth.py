"""The MAC core (glyco_ros/message_auth.py) on real message objects: any altered byte of any field,
a replay, another key, another sender or topic is rejected; key files readable by others refused."""
import math
import os
import stat

import pytest
from diagnostic_msgs.msg import DiagnosticStatus, KeyValue

from glyco_ros import input_msg, status_msg, tick_msg
from glyco_ros.message_auth import (KeyFileError, Signer, Verifier, read_key_file, settings_from_env,
                                    split_frame, write_key_file)
from glyco_ros.measurement_msg import from_joint_state, to_joint_state

KEY, OTHER = b"k" * 32, b"o" * 32
SENDER, TOPIC = "/perfusion/safety_filter", "/perfusion/u_applied"


class _Clock:
    def __init__(self, t=1_000_000_000_000):
        self.t = t

    def __call__(self):
        self.t += 1
        return self.t


def _u(k=3, u=0.4):
    return input_msg.to_joint_state(k, u, [0.5, 0.6])


def _status(k=3):
    return status_msg.to_msg("/perfusion/safety_filter", DiagnosticStatus.OK, f"sample {k}",
                             {"sample": k, "theta": 0.1, "u_d": 0.3, "u_applied": 0.3})


def test_a_signed_message_verifies_once_and_its_readers_ignore_the_tag():
    msg = Signer(KEY, SENDER, TOPIC).sign(_u())
    assert split_frame(msg.header.frame_id)[0] == input_msg.FRAME
    assert input_msg.from_joint_state(msg) == (3, 0.4, [0.5, 0.6])
    v = Verifier(KEY, SENDER, TOPIC)
    verdict = v.check(msg)
    assert verdict.ok, verdict.reason
    verdict.accept()
    again = v.check(msg)
    assert not again.ok and again.reason.startswith("replay")


def _tamperings_joint_state():
    def stamp(m):
        m.header.stamp.nanosec += 1

    def frame(m):
        m.header.frame_id = "x" + m.header.frame_id

    def name(m):
        m.name[1] = "u_applieD"

    def position(m):
        p = list(m.position)
        p[1] = math.nextafter(p[1], 1.0)   # one bit of one float64
        m.position = p

    def velocity(m):
        m.velocity = [0.0]

    def mac(m):
        head, tag = split_frame(m.header.frame_id)
        m.header.frame_id = f"{head}|auth={tag[:-1]}{'0' if tag[-1] != '0' else '1'}"

    def counter(m):
        head, tag = split_frame(m.header.frame_id)
        v, s, n, t, h = tag.split(":")
        m.header.frame_id = f"{head}|auth={v}:{s}:{int(n) + 1}:{t}:{h}"

    def time_(m):
        head, tag = split_frame(m.header.frame_id)
        v, s, n, t, h = tag.split(":")
        m.header.frame_id = f"{head}|auth={v}:{s}:{n}:{int(t) + 1}:{h}"
    return [stamp, frame, name, position, velocity, mac, counter, time_]


@pytest.mark.parametrize("tamper", _tamperings_joint_state(), ids=lambda f: f.__name__)
def test_any_altered_field_of_a_joint_state_is_rejected(tamper):
    msg = Signer(KEY, SENDER, TOPIC).sign(_u())
    tamper(msg)
    verdict = Verifier(KEY, SENDER, TOPIC).check(msg)
    assert not verdict.ok


@pytest.mark.parametrize("field", ["level", "name", "message", "hardware_id", "key", "value",
                                   "extra", "drop"])
def test_any_altered_field_of_a_status_is_rejected(field):
    msg = Signer(KEY, SENDER, "/perfusion/safety_filter/status").sign(_status(), KeyValue)
    if field == "level":
        msg.level = DiagnosticStatus.WARN
    elif field in ("name", "message", "hardware_id"):
        setattr(msg, field, getattr(msg, field) + "!")
    elif field == "key":
        msg.values[1].key = "thetA"
    elif field == "value":
        msg.values[1].value = "0.10000000000000002"
    elif field == "extra":
        msg.values.insert(0, KeyValue(key="certified", value="True"))
    else:
        del msg.values[0]
    assert not Verifier(KEY, SENDER, "/perfusion/safety_filter/status").check(msg).ok
    assert "auth" not in status_msg.values_of(msg)


def test_another_key_sender_or_topic_is_rejected():
    msg = Signer(KEY, SENDER, TOPIC).sign(_u())
    for verifier in (Verifier(OTHER, SENDER, TOPIC), Verifier(KEY, "/perfusion/intruder", TOPIC),
                     Verifier(KEY, SENDER, "/perfusion/measurement")):
        verdict = verifier.check(msg)
        assert not verdict.ok and verdict.reason.startswith("bad MAC"), verdict.reason
    assert Verifier(KEY, SENDER, TOPIC).check(_u()).reason == "no auth tag"


def test_an_earlier_message_is_a_replay_and_a_restarted_sender_is_heard():
    clock = _Clock()
    first = Signer(KEY, SENDER, TOPIC, clock=clock)
    a, b = first.sign(_u(1)), first.sign(_u(2))
    v = Verifier(KEY, SENDER, TOPIC, clock=clock)
    v.check(b).accept()
    assert v.check(a).reason.startswith("replay")      # delivered late or replayed: older counter
    restarted = Signer(KEY, SENDER, TOPIC, clock=clock)  # a later session starts its counter at 1
    c = restarted.sign(_u(3))
    verdict = v.check(c)
    assert verdict.ok
    verdict.accept()
    d = first.sign(_u(4))      # the old session, although its counter is higher: a replay
    assert v.check(d).reason.startswith("replay")


def test_an_unaccepted_verdict_leaves_the_counter():
    s, v = Signer(KEY, SENDER, TOPIC), Verifier(KEY, SENDER, TOPIC)
    msg = s.sign(_u())
    assert v.check(msg).ok and v.check(msg).ok     # checked twice, never accepted: still fresh


def test_the_freshness_window_refuses_an_old_or_future_send_time():
    clock = _Clock()
    msg = Signer(KEY, SENDER, TOPIC, clock=clock).sign(_u())
    clock.t += int(601e9)
    verdict = Verifier(KEY, SENDER, TOPIC, max_age_s=600, clock=clock).check(msg)
    assert not verdict.ok and verdict.reason.startswith("stale"), verdict.reason
    clock.t -= int(1202e9)
    assert Verifier(KEY, SENDER, TOPIC, max_age_s=600, clock=clock).check(msg).reason.startswith("stale")
    assert Verifier(KEY, SENDER, TOPIC, max_age_s=math.inf, clock=clock).check(msg).ok


def test_measurement_and_tick_round_trip_with_the_tag():
    class M:
        k, t_min, q_glc, p_g0, q_glc_nominal, p_g0_true, mu, u_applied, delay_min = \
            4, 20.0, 1.5, 10.0, 1.4, 9.0, 0.3, 0.5, 0.0
        x = [1.0] * 22
    msg = Signer(KEY, "/perfusion/perfusion_sim", "/perfusion/measurement").sign(to_joint_state(M, 1.0))
    assert from_joint_state(msg)["sample"] == 4
    tick = Signer(KEY, "/perfusion/glyco_guard_supervisor", "/perfusion/scenario/tick").sign(
        tick_msg.to_joint_state(7))
    assert tick_msg.from_joint_state(tick) == 7
    assert Verifier(KEY, "/perfusion/glyco_guard_supervisor", "/perfusion/scenario/tick").check(tick).ok


def test_key_files_are_0600_and_others_are_refused(tmp_path):
    path = write_key_file(tmp_path / "k")
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o600 and len(read_key_file(path)) == 32
    with pytest.raises(FileExistsError):
        write_key_file(path)                      # never overwritten
    os.chmod(path, 0o644)
    with pytest.raises(KeyFileError, match=rf"key file {path}: mode 0644 .* refused"):
        read_key_file(path)
    with pytest.raises(KeyFileError, match="refused"):
        settings_from_env({"GLYCO_GUARD_KEY_FILE": str(path)})
    os.chmod(path, 0o600)
    (tmp_path / "short").write_text("abcd\n")
    os.chmod(tmp_path / "short", 0o600)
    with pytest.raises(KeyFileError, match="at least 32"):
        read_key_file(tmp_path / "short")
    with pytest.raises(KeyFileError, match="No such file"):
        read_key_file(tmp_path / "missing")


def test_without_a_key_a_node_refuses_unless_auth_is_explicitly_off(tmp_path):
    with pytest.raises(KeyFileError, match="GLYCO_GUARD_AUTH=off"):
        settings_from_env({})
    off = settings_from_env({"GLYCO_GUARD_AUTH": "off"})
    assert not off.enabled
    on = settings_from_env({"GLYCO_GUARD_KEY_FILE": str(write_key_file(tmp_path / "k")),
                            "GLYCO_GUARD_AUTH": "off"})
    assert on.enabled          # a key file wins over 'off'


def test_key_new_writes_a_private_key_and_keeps_an_existing_one(tmp_path):
    from glyco_guard.cli import main
    path = tmp_path / "shared.key"
    assert main(["key", "new", str(path)]) == 0
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o600 and len(read_key_file(path)) == 32
    before = path.read_text()
    assert main(["key", "new", str(path)]) == 2 and path.read_text() == before


def test_serve_needs_a_private_key_file(tmp_path, capsys, monkeypatch):
    """`serve` (nodes for another host's run) starts nothing without the shared key, or with a key
    file others may read, and names the remedy or the file."""
    from glyco_guard.cli import main
    monkeypatch.delenv("GLYCO_GUARD_KEY_FILE", raising=False)
    base = ["serve", "--nodes", "safety_filter", "--domain", "7", "--out", str(tmp_path / "o")]
    assert main(base) == 64 and "--key-file PATH is required" in capsys.readouterr().err
    key = write_key_file(tmp_path / "k")
    key.chmod(0o640)
    assert main(base + ["--key-file", str(key)]) == 64     # EX_USAGE (glyco_ros/exit_codes.py)
    assert f"key file {key}: mode 0640" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
