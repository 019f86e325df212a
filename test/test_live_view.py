"""The live view inside a real `glyco-guard run --live PORT`: what a Foxglove client receives is the bag.

A protocol client of our own (websockets, test/helpers/foxglove_ws_client.py) connects before the
graph starts, subscribes to every channel the view advertises, and after the run its u_applied and
q_glc messages are decoded from CDR with rosbags' typestore and compared with the audit bag (rosbags
AnyReader). With `--live-rate 0` (every message): same samples, same values, same bytes. Sampled
(the default): fewer messages, each one the bag's, in order, ending with the run's last. The
operator layout must only name channels the view advertised, so a renamed topic or field fails
here, not as a blank panel in the control room.
"""
import json
import os
import socket
import sys
import time

from rosbags.highlevel import AnyReader

from audit_recorder.bag_writer import TYPESTORE
from glyco_guard.live import layout as live_layout
from glyco_guard.proc.supervision import Child
from ros_fixtures import HELPERS, REPO, run_cli

sys.path.insert(0, str(HELPERS))
from foxglove_ws_client import FoxgloveClient  # noqa: E402
import pytest

pytestmark = pytest.mark.ros   # starts ROS 2 processes (pytest -m 'not ros' skips them)

NS = "/perfusion"
SAMPLES = 40
REQUIRED = [f"{NS}/measurement", f"{NS}/u_desired", f"{NS}/u_applied", f"{NS}/q_glc", f"{NS}/p_g0",
            f"{NS}/safety_filter/status", f"{NS}/margin_adaptor/status", "/diagnostics",
            "/parameter_events"]
GLOBAL = ("/diagnostics", "/parameter_events")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _bag(bag_dir):
    """topic -> [(decoded message, raw CDR)] in the bag, in order."""
    out = {}
    with AnyReader([bag_dir], default_typestore=TYPESTORE) as reader:
        for conn, _, raw in reader.messages():
            out.setdefault(conn.topic, []).append((reader.deserialize(raw, conn.msgtype), bytes(raw)))
    return out


def _run_with_client(out, samples: int, *extra: str):
    """A run with `--live` and a client subscribed to everything; (summary, client, port)."""
    port = _free_port()
    client = FoxgloveClient(f"ws://127.0.0.1:{port}", connect_timeout=120)   # retries until up
    try:
        # exit 1 = degraded: a fallback on a loaded host is not the view's doing (checked below)
        s = run_cli(out, "--scenario", "smoke", "--samples", str(samples), "--live", str(port),
                    *extra)
        time.sleep(0.5)
    finally:
        client.close()
    assert client.error is None, repr(client.error)
    return s, client, port


def test_every_message_live_view_streams_what_the_bag_records(tmp_path):
    s, client, port = _run_with_client(tmp_path / "run", SAMPLES, "--live-rate", "0")
    assert client.subprotocol == "foxglove.sdk.v1", client.subprotocol
    # the view adds no error and no sender to the graph (a fallback from the filter's wall-clock
    # deadline on a loaded 2-core machine is possible and not the view's doing)
    assert s["status"] in ("ok", "degraded") and not s["errors"], s["errors"]
    assert s["foreign_publishers"] == {} and s["samples"] == SAMPLES, s
    run_log = (tmp_path / "run" / "run.log").read_text()
    assert f"live view on ws://127.0.0.1:{port}, every message" in run_log

    # every required topic advertised with its ROS 2 schema (what Foxglove needs to decode CDR)
    advertised = {ch["topic"]: ch for ch in client.channels.values()}
    for topic in REQUIRED:
        ch = advertised.get(topic)
        assert ch is not None, f"{topic} not advertised: {sorted(advertised)}"
        assert (ch["encoding"], ch["schemaEncoding"]) == ("cdr", "ros2msg"), ch
        assert ch["schema"] == TYPESTORE.generate_msgdef(ch["schemaName"], ros_version=2)[0], topic
        assert client.of(topic), f"nothing received on {topic}"

    bag = _bag(tmp_path / "run" / "bag")

    # u_applied (sensor_msgs/JointState: sample, u_applied, plan.*): decoded from the live CDR
    live_u = [TYPESTORE.deserialize_cdr(p, "sensor_msgs/msg/JointState") for _, p in
              client.of(f"{NS}/u_applied")]
    bag_u = [m for m, _ in bag[f"{NS}/u_applied"]]
    assert len(live_u) == len(bag_u) >= SAMPLES       # the filter may answer the last measurement
    for a, b in zip(live_u, bag_u):
        assert list(a.name) == list(b.name) and list(a.name[:2]) == ["sample", "u_applied"]
        assert list(a.position) == list(b.position)          # sample k, u_k, certified plan
    assert [int(m.position[0]) for m in live_u] == list(range(len(bag_u)))

    # q_glc (std_msgs/Float64), every sample including the initial measurement
    live_q = [TYPESTORE.deserialize_cdr(p, "std_msgs/msg/Float64").data
              for _, p in client.of(f"{NS}/q_glc")]
    assert live_q == [m.data for m, _ in bag[f"{NS}/q_glc"]] and len(live_q) == SAMPLES + 1
    # not re-encoded on the way: the very bytes DDS delivered to the recorder
    assert [p for _, p in client.of(f"{NS}/q_glc")] == [r for _, r in bag[f"{NS}/q_glc"]]

    # the derived JSON channel carries the filter's record: theta in force per sample = the bag's
    bag_theta = {}
    for m, _ in bag[f"{NS}/safety_filter/status"]:
        v = {kv.key: kv.value for kv in m.values}
        bag_theta[int(v["sample"])] = float(v["theta"])
    live_filter = [json.loads(p) for _, p in client.of("/glyco_guard/live/filter")]
    assert {int(v["sample"]): v["theta"] for v in live_filter} == bag_theta
    limits = [json.loads(p) for _, p in client.of("/glyco_guard/live/limits")]
    assert limits and limits[-1] == {"q_glc_max": 1.67, "p_g0_target": 35.0}

    # the shipped layout is the generated one, and every path in it names an advertised channel
    shipped = json.loads(live_layout.LAYOUT_FILE.read_text())
    assert shipped == live_layout.build(NS), "config/foxglove_layout.json is stale: regenerate it"
    for path in live_layout.topic_paths(shipped):
        topic = path.split(".", 1)[0]
        assert topic in advertised, f"layout path {path}: no channel {topic}"
        if "." in path and topic.startswith("/glyco_guard/live/"):
            field = path.split(".", 1)[1]
            got = [json.loads(p) for _, p in client.of(topic)]
            assert any(field in v for v in got), f"layout path {path}: no field {field}"


def _is_subsequence(part: list, whole: list) -> bool:
    it = iter(whole)
    return all(any(x == y for y in it) for x in part)


@pytest.mark.parametrize("source", ["bag", "dds"])
def test_sampled_live_view_forwards_the_newest_of_what_the_bag_records(tmp_path, source):
    """Default mode: the newest message per topic at 10 Hz, read from the bag the recorder on this
    host writes (the default when it records here: no DDS reader at all) or over DDS (a host
    without the recorder). Every forwarded message must be one the bag has (same bytes), none twice
    or out of order, enough of them to plot, and the last one the run's last (a viewer ends on the
    final state, not a poll before it). Over DDS, on a loaded host, the view's readers match late
    and its 1 %-of-a-core budget slows its polls; the loop off rclpy's executor runs ~100 samples/s
    here, so a run of a few seconds (200 / 600 samples) leaves enough polls to plot."""
    samples = 200 if source == "bag" else 600
    s, client, port = _run_with_client(tmp_path / "run", samples, *(
        ["--live-source", "dds"] if source == "dds" else []))
    assert s["status"] in ("ok", "degraded") and not s["errors"], s["errors"]
    assert s["foreign_publishers"] == {} and s["samples"] == samples, s
    run_log = (tmp_path / "run" / "run.log").read_text()
    what = "read from the audit bag" if source == "bag" else "over DDS"
    assert f"live view on ws://127.0.0.1:{port}, newest message per topic at <= 10 Hz within " \
        f"1 % of a core, {what}" in run_log
    stats = json.loads(next(ln for ln in run_log.splitlines()
                            if "live view: {" in ln).split("live view: ", 1)[1])
    assert stats["source"] == source and stats["errors"] == [], stats
    assert stats["cpu_budget_pct"] == 1.0 and 1.0 <= stats["mean_poll_hz"] <= 10.5, stats
    if source == "bag":     # it never joined the DDS network: no reader, so nothing sent to it
        assert stats["readers_made"] == 0 and stats["bag_bytes_read"] > 0, stats
    else:
        assert stats["readers_made"] >= 2, stats
    advertised = {ch["topic"] for ch in client.channels.values()}
    assert set(REQUIRED) <= advertised, sorted(advertised)
    bag = _bag(tmp_path / "run" / "bag")

    # u_applied carries its sample: each forwarded one is the bag's message of that sample
    bag_u = {int(m.position[0]): raw for m, raw in bag[f"{NS}/u_applied"]}
    live_u = [(int(TYPESTORE.deserialize_cdr(p, "sensor_msgs/msg/JointState").position[0]), p)
              for _, p in client.of(f"{NS}/u_applied")]
    ks = [k for k, _ in live_u]
    assert len(ks) >= 5 and ks == sorted(set(ks)), ks       # plottable; no repeats, in order
    assert all(p == bag_u[k] for k, p in live_u), "a forwarded u_applied differs from the bag's"
    assert ks[-1] == max(bag_u), (ks[-1], max(bag_u))

    # q_glc (Float64, no sample field): an ordered subsequence of the bag's bytes, ending with its last
    bag_q = [raw for _, raw in bag[f"{NS}/q_glc"]]
    live_q = [p for _, p in client.of(f"{NS}/q_glc")]
    assert len(live_q) >= 5 and _is_subsequence(live_q, bag_q) and live_q[-1] == bag_q[-1]

    # the derived filter record follows at the same rate: theta per sample as in the bag
    bag_theta = {int({kv.key: kv.value for kv in m.values}["sample"]):
                 float({kv.key: kv.value for kv in m.values}["theta"])
                 for m, _ in bag[f"{NS}/safety_filter/status"]}
    live_filter = [json.loads(p) for _, p in client.of("/glyco_guard/live/filter")]
    assert len(live_filter) >= 5
    assert all(bag_theta[int(v["sample"])] == v["theta"] for v in live_filter)
    # the shared topics are forwarded whole: every node's diagnostics reached the client
    diag = [TYPESTORE.deserialize_cdr(p, "diagnostic_msgs/msg/DiagnosticArray")
            for _, p in client.of("/diagnostics")]
    names = {st.name.split(":")[0] for d in diag for st in d.status}
    bag_names = {st.name.split(":")[0] for m, _ in bag["/diagnostics"] for st in m.status}
    assert names == bag_names, (names, bag_names)


def test_live_port_taken_fails_before_the_graph_starts(tmp_path):
    """An operator who asked for a view must hear that it could not start (not a silent run)."""
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        out = tmp_path / "run"
        run = Child([sys.executable, "-m", "glyco_guard.cli", "run", "--out", str(out), "--quiet",
                     "--scenario", "smoke", "--samples", "5", "--live", str(port)],
                    env=dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST"),
                    log_path=tmp_path / "run.log", cwd=REPO)
        try:
            code = run.wait(120)
        finally:
            run.stop(timeout=20)
    log = run.log_text()
    assert code != 0, log
    assert f"--live: cannot serve on 127.0.0.1:{port}" in log, log
    assert not (out / "pids.json").exists(), "nodes were started although the view failed"


JS = REPO / "test" / "js"


@pytest.fixture(scope="module")
def foxglove_js():
    """`node` and test/js/node_modules with the pinned @foxglove/ws-protocol (package-lock.json):
    `npm ci --offline` from npm's cache, else `npm ci` from the registry. Without Node the test
    is skipped on a developer's machine and fails in CI (CI set)."""
    import shutil
    import subprocess
    node, npm = shutil.which("node"), shutil.which("npm")
    if not (node and npm):      # a failure, never a skip: the test is the client users run
        pytest.fail("node and npm are needed for the Foxglove client test (test/js)")
    for offline in (["--offline"], []):
        done = subprocess.run([npm, "ci", "--no-audit", "--no-fund", *offline], cwd=JS,
                              capture_output=True, text=True, timeout=300)
        if done.returncode == 0:
            return node
    pytest.fail(f"npm ci in {JS} failed:\n{done.stdout[-2000:]}\n{done.stderr[-2000:]}")


def _js_client(node: str, url: str, out, *extra: str):
    """test/js/live_client.js in the background: it writes `out` when the server closes."""
    import subprocess
    return subprocess.Popen([node, str(JS / "live_client.js"), url, str(out),
                             "--connect-timeout", "120", *extra], cwd=JS,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _js_result(proc, out) -> dict:
    import subprocess
    try:
        proc.wait(30)
    except subprocess.TimeoutExpired:
        proc.terminate()                  # it writes what it has and says so in `errors`
        proc.wait(10)
    assert out.exists(), proc.stdout.read()
    return json.loads(out.read_text())


def _check_stream(who: str, received: list, channels: dict, bag: dict, every: bool) -> dict:
    """What one client received, (topic, log time ns, payload) in arrival order, against the bag:
    each payload decodes with its channel's schema and is one of the bag's messages of that
    topic, no message arrives twice (the payloads per topic are a sub-multiset of the bag's: the
    bag's /diagnostics and /parameter_events messages all differ, by stamp at least), the log
    time on each channel never decreases; every message mode: exactly the bag's messages of each
    topic of the namespace, and at least the bag's /parameter_events. Returns topic -> count."""
    from collections import Counter
    by_topic: dict = {}
    for topic, t, payload in received:
        by_topic.setdefault(topic, []).append((t, payload))
    for topic, got in by_topic.items():
        times = [t for t, _ in got]
        back = [(a, b) for a, b in zip(times, times[1:]) if b < a]
        assert not back, f"{who}: {topic}: log time went back {len(back)} times, e.g. {back[:3]}"
        if topic.startswith("/glyco_guard/live/"):
            continue                       # made by the view: checked by the tests above
        ch = channels[topic]
        for _, payload in got:             # decodes with the schema the channel advertised
            TYPESTORE.deserialize_cdr(payload, ch["schemaName"])
        want = Counter(raw for _, raw in bag[topic])
        have = Counter(p for _, p in got)
        if every and topic in GLOBAL:
            # over DDS from before the first node starts, the view also gets what the recorder
            # missed (each node's parameter declarations at its start; diagnostics before its
            # reader matched), and identical payloads are real there (a node's diagnostics
            # stamped 0 before the first sample): each take is forwarded once, by construction. (Not
            # checked: that it gets all the bag's /diagnostics; once in three runs at load ~20
            # none of the recorder's own arrived, matched late or never, the rest did)
            if topic == "/parameter_events":
                # the run's own message tally (run/counter_node.py: PublishedCounter) is a participant made
                # after the view's readers: its one start-up event can go out before DDS matched
                # them (volatile, a late writer), the recorder's older reader had matched
                lost = [raw for raw in want - have if b"glyco_guard_published_counter" not in raw]
                assert not lost, f"{who}: {topic}: recorded messages that never arrived"
            continue
        extra = have - want
        assert not extra, (f"{who}: {topic}: {sum(extra.values())} of {len(got)} messages are "
                           f"not the bag's or arrived more often than recorded ({len(bag[topic])})")
        if every:                          # the loop's own topics: all of them from the first
            raws = [raw for _, raw in bag[topic]]
            start = raws.index(got[0][1]) if got[0][1] in raws else 0
            # a channel advertised when its first message came can lose that one message to the
            # client's subscribe (every-message mode keeps no backlog); never more, nothing later
            assert start <= 1, f"{who}: {topic}: the first {start} recorded messages never arrived"
            want = Counter(raws[start:])
            assert have == want, f"{who}: {topic}: {len(got)} received, {len(bag[topic])} recorded"
    return {t: len(v) for t, v in by_topic.items()}


@pytest.mark.parametrize("rate", ["10", "0"])
def test_the_official_foxglove_client_gets_each_message_once_in_time_order_then_the_end(
        tmp_path, foxglove_js, rate):
    """The live view as real Foxglove clients see it: the official @foxglove/ws-protocol client
    (FoxgloveClient over `ws`, offering foxglove.sdk.v1) and our websockets client watch the same
    run. Sampled from the bag (the default) and every message: each message decodes and is the
    bag's, none arrives twice (the first version re-sent /diagnostics and /parameter_events 1-8
    times per poll: 237 received for the bag's 40), each channel's log time never decreases, and
    at the end a status message says the run ended, after every message, then the server closes
    cleanly (foxglove-sdk's close frame has no code: 1005). The same client offering only its
    default foxglove.websocket.v1 is refused with the SDK's 400."""
    port = _free_port()
    url = f"ws://127.0.0.1:{port}"
    js = _js_client(foxglove_js, url, tmp_path / "js.json")
    legacy = _js_client(foxglove_js, url, tmp_path / "legacy.json",
                        "--subprotocols", "foxglove.websocket.v1")
    py = FoxgloveClient(url, connect_timeout=120)
    try:
        s = run_cli(tmp_path / "run", "--scenario", "smoke", "--samples", str(SAMPLES),
                    "--live", str(port), "--live-rate", rate)
        got, old = _js_result(js, tmp_path / "js.json"), _js_result(legacy, tmp_path / "legacy.json")
        time.sleep(0.5)
    finally:
        for proc in (js, legacy):
            if proc.poll() is None:
                proc.kill()
        py.close()
    assert s["samples"] == SAMPLES and not s["errors"], s["errors"]
    assert old["rejected"] == {"status": 400, "body": "Missing expected sec-websocket-protocol "
                                                      "header"}, old
    assert old["defaultSubprotocol"] == "foxglove.websocket.v1"
    assert got["subprotocol"] == "foxglove.sdk.v1" and got["errors"] == [], got["errors"]
    assert py.error is None and py.subprotocol == "foxglove.sdk.v1", repr(py.error)
    bag = _bag(tmp_path / "run" / "bag")

    import base64
    js_channels = {ch["topic"]: ch for ch in got["channels"].values()}
    js_msgs = [(tp, int(t), base64.b64decode(p)) for tp, t, p in got["messages"]]
    counts = {}
    for who, received, channels in (("@foxglove/ws-protocol", js_msgs, js_channels),
                                    ("websockets client", list(py.messages),
                                     {ch["topic"]: ch for ch in py.channels.values()})):
        counts[who] = _check_stream(who, received, channels, bag, every=rate == "0")
        assert set(REQUIRED) <= set(counts[who]), sorted(counts[who])
        if rate != "0":                    # read from the bag: never more than it holds
            for topic in GLOBAL:
                assert counts[who][topic] <= len(bag[topic]), (who, topic, counts[who][topic])
    # the end: one status naming the run's end, after the last message, then a clean close
    end = [st for st in got["statuses"] if st.get("id") == "glyco_guard.live.end"]
    assert len(end) == 1 and end[0]["level"] == 0, got["statuses"]
    assert f"the run ended at sample {SAMPLES} of {SAMPLES}" in end[0]["message"], end
    assert end[0]["afterMessages"] == len(js_msgs), (end, len(js_msgs))
    assert got["close"]["wasClean"] and got["close"]["code"] in (1000, 1005), got["close"]
    py_end = [st for st in py.statuses if st.get("id") == "glyco_guard.live.end"]
    assert len(py_end) == 1 and py_end[0]["after_messages"] == len(py.messages), py.statuses
    assert py.closed_by_server and py.close_code in (1000, 1005), py.close_code
    # sampled, the viewer still ends on the run's last state
    last_u = TYPESTORE.deserialize_cdr([p for tp, _, p in js_msgs if tp == f"{NS}/u_applied"][-1],
                                       "sensor_msgs/msg/JointState")
    assert int(last_u.position[0]) == max(int(m.position[0]) for m, _ in bag[f"{NS}/u_applied"])
    stats = json.loads(next(ln for ln in (tmp_path / "run" / "run.log").read_text().splitlines()
                            if "live view: {" in ln).split("live view: ", 1)[1])
    print(f"rate {rate}: received {counts}; bag {({t: len(v) for t, v in bag.items()})}; "
          f"log times raised {stats['log_time_raised']}")
