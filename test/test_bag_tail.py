"""BagTail follows bags as the recorder writes them: each message once, in order, across segment
rollovers and a respawned recorder's second bag; a record still being appended is not read until
it is complete. Real BagWriter files, no ROS."""
from pathlib import Path

from audit_recorder.bag_tail import BagTail
from audit_recorder.bag_writer import TYPESTORE, BagWriter
from audit_recorder.segments import segment_paths

F64 = "std_msgs/msg/Float64"


def _cdr(value: float) -> bytes:
    return bytes(TYPESTORE.serialize_cdr(TYPESTORE.types[F64](data=value), F64))


def _values(messages) -> list[tuple[str, float]]:
    return [(m.topic, TYPESTORE.deserialize_cdr(m.data, m.msgtype).data) for m in messages]


def test_tail_reads_each_new_message_once_across_segments_and_bags(tmp_path):
    root = tmp_path / "run"
    w = BagWriter(root / "bag", segment_max_bytes=600, fsync=False)
    w.add_topic("/p/q_glc", F64)
    w.add_topic("/p/u", F64)
    tail = BagTail(root, relist_s=0)
    assert list(tail.read_new()) == []
    for i in range(5):
        w.write("/p/q_glc", _cdr(i), 1000 + i, 1000 + i)
    first = list(tail.read_new())
    assert _values(first) == [("/p/q_glc", float(i)) for i in range(5)]
    assert [m.log_time for m in first] == [1000 + i for i in range(5)]
    assert list(tail.read_new()) == []                       # nothing new: nothing again
    for i in range(5, 40):                                   # rolls over several segments
        w.write("/p/u" if i % 2 else "/p/q_glc", _cdr(i), 1000 + i, 1000 + i)
        if i % 7 == 0:
            assert len(list(tail.read_new())) > 0
    got = first + [m for m in BagTail(root, relist_s=0).read_new()][5:]
    assert len(segment_paths(root / "bag")) > 2
    w.close()
    # a respawned recorder writes a second bag beside the first
    w2 = BagWriter(root / "bag.1", fsync=False)
    w2.add_topic("/p/q_glc", F64)
    w2.write("/p/q_glc", _cdr(99.0), 5000, 5000)
    fresh = BagTail(root, relist_s=0)
    all_values = _values(fresh.read_new())
    assert all_values[:40] == _values(got) and len(got) == 40
    assert all_values[40:] == [("/p/q_glc", 99.0)]
    w2.close()


def test_a_record_still_being_written_is_read_only_once_complete(tmp_path):
    src = tmp_path / "src"
    w = BagWriter(src / "bag", fsync=False)
    w.add_topic("/p/q_glc", F64)
    for i in range(3):
        w.write("/p/q_glc", _cdr(i), 10 + i, 10 + i)
    full = segment_paths(src / "bag")[0].read_bytes()
    w.close()
    follow = tmp_path / "follow" / "bag"
    follow.mkdir(parents=True)
    seg = follow / "bag_0.mcap"
    tail = BagTail(follow.parent, relist_s=0)
    seen: list = []
    for cut in range(0, len(full) + 1, 37):                   # the file grows in torn steps
        seg.write_bytes(full[:cut])
        seen += tail.read_new()
    seg.write_bytes(full)
    seen += tail.read_new()
    assert _values(seen) == [("/p/q_glc", 0.0), ("/p/q_glc", 1.0), ("/p/q_glc", 2.0)]
    assert tail.bytes_read <= len(full) and list(tail.read_new()) == []


def test_a_missing_folder_is_followed_once_it_appears(tmp_path):
    tail = BagTail(tmp_path / "later", relist_s=0)
    assert list(tail.read_new()) == []
    w = BagWriter(Path(tmp_path / "later" / "bag"), fsync=False)
    w.add_topic("/p/q_glc", F64)
    w.write("/p/q_glc", _cdr(1.5), 1, 1)
    assert _values(tail.read_new()) == [("/p/q_glc", 1.5)]
    w.close()


def test_compressed_chunks_read_as_mcaps_own_reader_reads_them(tmp_path):
    """Our recorder writes uncompressed chunks (read by the fast path); a zstd-chunked bag (another
    writer's) goes through mcap's own chunk reader and gives the same messages as mcap's reader."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer

    folder = tmp_path / "other"
    folder.mkdir()
    path = folder / "other_0.mcap"
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=200, compression=CompressionType.ZSTD)
        w.start(profile="ros2", library="test")
        sid = w.register_schema(F64, "ros2msg", b"float64 data")
        cid = w.register_channel("/p/q_glc", "cdr", sid)
        for i in range(30):
            w.add_message(cid, log_time=i, data=_cdr(i / 10), publish_time=i)
        w.finish()
    with open(path, "rb") as f:
        expect = [(c.topic, m.log_time, m.data) for _, c, m in make_reader(f).iter_messages()]
    got = [(m.topic, m.log_time, m.data) for m in BagTail(tmp_path).read_new()]
    assert got == expect and len(got) == 30


def test_newest_only_equals_the_tail_of_everything(tmp_path):
    """read_newest keeps, per topic, the last `depth` of what read_new would give (receive order
    across two bags), decoding nothing else; a second look gives only what came after."""
    root = tmp_path / "run"
    writers = [BagWriter(root / "bag", segment_max_bytes=700, fsync=False),
               BagWriter(root / "bag.1", fsync=False)]
    for w in writers:
        w.add_topic("/p/q_glc", F64)
        w.add_topic("/diagnostics", F64)
    t = 0
    for i in range(60):
        for w in writers:
            t += 1
            w.write("/p/q_glc" if i % 3 else "/diagnostics", _cdr(t), t, t)
    everything = list(BagTail(root, relist_s=0).read_new())
    tail = BagTail(root, relist_s=0)
    newest = tail.read_newest({"/diagnostics": 4})
    for topic, depth in (("/p/q_glc", 1), ("/diagnostics", 4)):
        expect = sorted((m for m in everything if m.topic == topic), key=lambda m: m.log_time)
        assert [(m.log_time, m.data) for m in newest[topic]] == \
            [(m.log_time, m.data) for m in expect[-depth:]]
    assert tail.messages == 120 and tail.read_newest() == {}
    writers[1].write("/p/q_glc", _cdr(-1.0), 10**6, 10**6)
    assert _values(tail.read_newest()["/p/q_glc"]) == [("/p/q_glc", -1.0)]
    for w in writers:
        w.close()
    tail.close()
