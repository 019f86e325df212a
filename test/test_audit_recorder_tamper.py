"""The hash chain names the first altered, removed or inserted record; a clean bag verifies OK."""
import json

import pytest
from rosbags.typesys.stores.ros2_jazzy import std_msgs__msg__Float64 as Float64

from audit_recorder import hashchain
from audit_recorder.bag_writer import TYPESTORE, BagWriter, new_writer
from audit_recorder.segments import SegmentScan, iter_segment, segment_paths
from test_audit_recorder import cli

N, TARGET = 40, 17


def cdr(value):
    return bytes(TYPESTORE.serialize_cdr(Float64(data=value), "std_msgs/msg/Float64"))


def make_bag(path, key=None):
    writer = BagWriter(path, segment_max_bytes=1500, hmac_key=key, fsync=False)
    for topic in ("/a", "/b"):
        writer.add_topic(topic, "std_msgs/msg/Float64")
    for i in range(N):
        writer.write("/a" if i % 2 else "/b", cdr(1000.0 + i), 10_000 + i, 9_000 + i)
    return writer.close()


def rewrite(bag, edit):
    """Rewrite the segment holding record TARGET; edit(writer, ids, channel, msg) writes or not."""
    for path in segment_paths(bag):
        scan = SegmentScan()
        records = list(iter_segment(path, scan))
        if not any(m.sequence == TARGET for _, m in records):
            continue
        with open(path, "wb") as f:
            w = new_writer(f)
            ids = {}
            for channel, msg in records:
                if channel.topic not in ids:
                    s = scan.schemas[channel.schema_id]
                    sid = w.register_schema(s.name, s.encoding, s.data)
                    ids[channel.topic] = w.register_channel(channel.topic, "cdr", sid,
                                                            dict(channel.metadata))
                edit(w, ids, channel, msg)
            w.finish()
        return


def add(w, ids, channel, msg, data=None):
    w.add_message(ids[channel.topic], log_time=msg.log_time, data=data or msg.data,
                  publish_time=msg.publish_time, sequence=msg.sequence)


@pytest.fixture
def bag(tmp_path):
    make_bag(tmp_path / "bag")
    return tmp_path / "bag"


def test_untouched_bag_verifies_ok(bag):
    assert len(segment_paths(bag)) > 1
    result = cli("verify", str(bag))
    assert result.returncode == 0 and result.stdout.startswith(f"OK: {N} records"), result.stdout


def test_flipped_byte_is_named(bag):
    needle = cdr(1000.0 + TARGET)
    for path in segment_paths(bag):
        raw = bytearray(path.read_bytes())
        at = raw.find(needle)
        if at >= 0:
            raw[at + len(needle) - 1] ^= 0x01
            path.write_bytes(bytes(raw))
    result = cli("verify", str(bag))
    assert result.returncode == 1
    assert f"altered: record {TARGET} (topic /a" in result.stdout and "data" in result.stdout


def test_deleted_record_is_named(bag):
    rewrite(bag, lambda w, ids, c, m: None if m.sequence == TARGET else add(w, ids, c, m))
    result = hashchain.verify(bag)
    assert not result.ok and "removed" in result.message
    assert (result.failed_index, result.failed_topic) == (TARGET, "/a")


def test_inserted_record_is_named(bag):
    def edit(w, ids, c, m):
        if m.sequence == TARGET:
            add(w, ids, c, m, data=cdr(-1.0))  # forged message before the real one
        add(w, ids, c, m)
    rewrite(bag, edit)
    result = hashchain.verify(bag)
    assert not result.ok and "inserted" in result.message, result.message
    assert result.failed_index == TARGET


def test_edited_chain_file_is_named(bag):
    path = bag / hashchain.CHAIN_FILE
    lines = path.read_text().splitlines()
    entry = json.loads(lines[TARGET + 1])
    entry["log_time"] += 1
    lines[TARGET + 1] = json.dumps(entry)
    path.write_text("\n".join(lines) + "\n")
    result = hashchain.verify(bag)
    assert not result.ok and "chain file altered" in result.message
    assert result.failed_index == TARGET


def test_truncating_both_files_needs_the_anchor(bag):
    head = hashchain.verify(bag).head
    path = bag / hashchain.CHAIN_FILE
    path.write_text("".join(path.read_text().splitlines(keepends=True)[:-1]))
    rewrite_last = segment_paths(bag)[-1]
    scan = SegmentScan()
    records = list(iter_segment(rewrite_last, scan))
    with open(rewrite_last, "wb") as f:
        w = new_writer(f)
        ids = {}
        for channel, msg in records[:-1]:
            if channel.topic not in ids:
                s = scan.schemas[channel.schema_id]
                ids[channel.topic] = w.register_channel(
                    channel.topic, "cdr", w.register_schema(s.name, s.encoding, s.data),
                    dict(channel.metadata))
            add(w, ids, channel, msg)
        w.finish()
    assert hashchain.verify(bag).ok  # consistent on its own: this is what anchors are for
    anchored = cli("verify", str(bag), "--expect-head", head)
    assert anchored.returncode == 1 and "anchor" in anchored.stdout


def test_hmac_chain_needs_the_key(tmp_path):
    key = b"secret-kept-outside-the-bag"
    make_bag(tmp_path / "bag", key=key)
    assert hashchain.verify(tmp_path / "bag", key=key).ok
    assert not hashchain.verify(tmp_path / "bag").ok
    wrong = hashchain.verify(tmp_path / "bag", key=b"guess")
    assert not wrong.ok and wrong.failed_index == 0


@pytest.mark.slow
def test_copied_and_renamed_bag_still_verifies_and_tampering_is_still_caught(bag, tmp_path):
    """Segments are found by their own names, not the folder's: an archived copy stays verifiable."""
    import shutil
    head = hashchain.verify(bag).head
    copy = tmp_path / "evidence" / "batch_42"
    shutil.copytree(bag, copy)
    assert segment_paths(copy) and all(p.name.startswith("bag_") for p in segment_paths(copy))
    result = cli("verify", str(copy), "--expect-head", head)
    assert result.returncode == 0 and result.stdout.startswith(f"OK: {N} records"), result.stdout
    info = cli("info", str(copy))
    assert info.returncode == 0 and f"messages: {N}" in info.stdout, info.stdout + info.stderr
    rewrite(copy, lambda w, ids, c, m: None if m.sequence == TARGET else add(w, ids, c, m))
    tampered = cli("verify", str(copy))
    assert tampered.returncode == 1 and f"removed: record {TARGET}" in tampered.stdout, tampered.stdout


def test_segment_slipped_into_a_renamed_bag_is_reported(bag, tmp_path):
    import shutil
    copy = tmp_path / "renamed"
    shutil.copytree(bag, copy)
    extra = tmp_path / "other"
    make_bag(extra)
    shutil.copy(segment_paths(extra)[0], copy / "zzz_99.mcap")
    result = hashchain.verify(copy)
    assert not result.ok and "inserted" in result.message, result.message
