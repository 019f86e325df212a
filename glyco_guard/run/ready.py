"""`glyco-guard run`, step 3a: wait until the graph is ready to start the plant.

Ready means more than "the processes are up": every subscription of the graph matched (only endpoints
of the declared type count; an operator's live-view readers do not stand in for a node's), each
node's `~/ready` answered (its own participant matched its volatile endpoints), and the trusted
controller's u_desired writer there. A start-up that cannot become ready fails with a message that
names who is missing and what the graph does show.
"""
from __future__ import annotations

import time

from glyco_guard.proc.graph_names import LIVE_VIEW_NODE, NAMESPACE
from glyco_guard.proc.supervision import raise_if_one_exited
from glyco_guard.run import controller_naming
from glyco_ros.graph_topics import declared_type, node_of, own


def wait_ready(node, executor, children, expect, timeout=90.0, expect_publishers=None,
                ready_services=(), view_topics=(), trusted=(), on_duplicate=None, watch=None,
                u_type=None, controller=None, user_controller=False):
    """Block until the plant's start service, every subscription in `expect`, every publisher in
    `expect_publishers` exist and each node in `ready_services` answers its `~/ready` with success
    (its volatile writers and readers matched by its own participant: glyco_ros.readiness).
    Only endpoints of the graph's declared type count (u_desired: `u_type`, the configured one);
    `watch` names the others as it goes.
    Meanwhile `on_duplicate(name, n)` is called once per name of `trusted` (fully qualified node
    names) that the graph lists more than once.
    `controller` (the trusted fqn, None: trust on first use): its u_desired writer is looked for
    by name, and a cause already known (it publishes u_desired as another type) fails at once."""
    from glyco_guard.run.supervisor_node import trigger_type

    duplicates: set = set()
    start_client = node.create_client(trigger_type(), "perfusion_sim/start")
    ready = {name: node.create_client(trigger_type(), f"{name}/ready") for name in ready_services}
    pending: dict = {}
    answers = {name: "no ~/ready service yet" for name in ready_services}
    deadline = time.monotonic() + timeout
    short, missing, no_writer_since, writer_since = [], [], None, None
    while time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.1)
        raise_if_one_exited(children)
        if on_duplicate is not None:
            for name, n in _duplicate_nodes(node, trusted).items():
                if name not in duplicates:
                    duplicates.add(name)
                    on_duplicate(name, n)
        if watch is not None:
            watch.poll()
        short = [(topic, n) for topic, n in expect.items() if _graph_subscribers(node, topic, u_type) < n]
        missing = [f"{topic} ({n} subscriber(s) wanted)" for topic, n in short] + \
            [f"{topic} ({n} publisher(s) wanted)" for topic, n in (expect_publishers or {}).items()
             if len(own(node.get_publishers_info_by_topic(topic), declared_type(topic, NAMESPACE, u_type))) < n]
        why, kind = controller_writer(node, controller, u_type)
        no_writer_since = (no_writer_since or time.monotonic()) if kind == "no_writer" else None
        if kind == "type" or (no_writer_since is not None
                              and time.monotonic() - no_writer_since > NO_WRITER_GRACE_S):
            raise RuntimeError(f"graph not ready: {why}" + (
                "" if kind == "type" else f" ({NO_WRITER_GRACE_S:g} s after it joined the graph)"))
        missing += [why] if why else []
        writer_since = None if kind else (writer_since or time.monotonic())
        if user_controller and controller and writer_since is not None and \
                time.monotonic() - writer_since < INPUT_GRACE_S and not _reads_the_plant(node, controller):
            # its input not matched yet: the plant's sample 0 would go unanswered (a fallback)
            missing.append(f"{controller}: no reader of {', '.join(PLANT_OUTPUTS)} yet")
        for name, client in ready.items():
            future, asked = pending.get(name, (None, 0.0))
            if future is not None and future.done():
                del pending[name]
                answer = future.result()
                answers[name] = "connected" if answer.success else answer.message
            elif future is not None and time.monotonic() - asked > READY_RETRY_S:
                # the service may answer before its reply reaches a reader discovery has not
                # matched yet (Fast DDS: "failed to send response (timeout)"): ask again
                client.remove_pending_request(future)
                del pending[name]
            elif future is None and answers[name] != "connected" and client.service_is_ready():
                pending[name] = (client.call_async(trigger_type().Request()), time.monotonic())
        missing += [f"{name}: {answers[name]}" for name in ready_services if answers[name] != "connected"]
        # an every-message live view promises every message from the first: its readers first
        missing += [f"{topic} (the live view's reader)" for topic in view_topics
                    if _graph_subscribers(node, topic, u_type) == len(own(
                        node.get_subscriptions_info_by_topic(topic), declared_type(topic, NAMESPACE, u_type)))]
        if not missing and start_client.service_is_ready():
            for client in ready.values():
                node.destroy_client(client)
            return start_client
    # who the supervisor's graph does show on each short topic: a failure that explains itself;
    # the controller's own reason first (the most common start-up problem of a new controller)
    missing = [f"{topic} ({n} subscriber(s) wanted, seen: {_subscriber_nodes(node, topic)})"
               for topic, n in short] + missing[len(short):]
    why, _ = controller_writer(node, controller, u_type)
    if why:
        missing = [why] + [m for m in missing if m != why]
    raise RuntimeError(f"graph not ready after {timeout} s: missing {missing or ['plant start service']}")


VIEW_MATCH_SETTLE_S = 2.0  # an every-message live view: this long for the writers to match its readers
READY_RETRY_S = 3.0      # a ~/ready call unanswered this long is asked again (a lost reply)
INPUT_GRACE_S = 10.0     # a user's controller with its writer up: this long for its reader of the plant
PLANT_OUTPUTS = ("measurement", "p_g0", "q_glc")


def _reads_the_plant(node, fqn: str) -> bool:
    """Whether node `fqn` reads one of the plant's outputs (a controller that reads something else,
    e.g. a plant gateway, is waited for INPUT_GRACE_S only)."""
    return any(node_of(i) == fqn for t in PLANT_OUTPUTS
               for i in node.get_subscriptions_info_by_topic(f"{NAMESPACE}/{t}"))


NO_WRITER_GRACE_S = 10.0    # the trusted node is up, but no u_desired writer for this long: fail


def controller_writer(node, fqn: str | None, u_type: str | None = None) -> tuple[str | None, str | None]:
    """What the trusted controller `fqn` still lacks for the graph, in words (None: its u_desired
    writer is there, of the declared type), and which case: 'type' (it publishes u_desired only
    as another type: known fatal, waiting cannot help), 'no_writer' (it is in the graph without
    one: fatal after NO_WRITER_GRACE_S), 'absent' (not in the graph yet) or None."""
    topic = f"{NAMESPACE}/u_desired"
    declared = declared_type(topic, NAMESPACE, u_type)
    writers = node.get_publishers_info_by_topic(topic)
    if fqn is None:     # trust on first use: any one writer of the declared type will do
        return (None, None) if own(writers, declared) else \
            ("no writer of u_desired (trust on first use: the first sole publisher is trusted)", "absent")
    mine = [w for w in writers if node_of(w) == fqn]
    if any(w.topic_type == declared for w in mine):
        return None, None
    if mine:
        return (f"node {fqn} publishes u_desired as {mine[0].topic_type} but the filter expects "
                f"{declared} (change the controller's type, or the filter's: --controller-type)"), "type"
    ns, base = controller_naming.split(fqn)
    if (base, ns) not in set(node.get_node_names_and_namespaces()):
        seen = sorted({node_of(w) for w in writers if w.topic_type == declared})
        return (f"no writer of u_desired from {fqn}: the node is not in the graph"
                + (f" (u_desired is published by {', '.join(seen)}: name that node with "
                   "--controller-node, or start yours as it)" if seen else "")), "absent"
    try:
        its = [(t, ty) for t, ty in node.get_publisher_names_and_types_by_node(base, ns)
               if not t.startswith(("/rosout", "/parameter_events"))]
    except Exception:    # noqa: BLE001 — the node left the graph between the two looks
        its = []
    listed = "; ".join(f"{t} as {', '.join(ty)}" for t, ty in its)
    return (f"no writer of u_desired from {fqn}: the node is in the graph but does not publish "
            f"{topic}" + (f" (it publishes {listed}: remap its output, e.g. --controller-remap "
                          f"{its[0][0].rsplit('/', 1)[-1]}:=u_desired)" if its else "")), "no_writer"


def _duplicate_nodes(node, trusted) -> dict:
    """Fully-qualified names among `trusted` that more than one node in the graph holds (issue #24:
    a node up under a trusted name before the run is an error named at start, not a silent pin)."""
    seen: dict = {}
    for name, ns in node.get_node_names_and_namespaces():
        fqn = f"{ns.rstrip('/')}/{name}"
        if fqn in trusted:
            seen[fqn] = seen.get(fqn, 0) + 1
    return {fqn: n for fqn, n in seen.items() if n > 1}


def _graph_subscribers(node, topic: str, u_type: str | None = None) -> int:
    """Subscribers of `topic` that are the graph's: an operator's live view (readers made while a
    Foxglove client watches) must not stand in for a node that has not subscribed yet.
    Only readers of the graph's type count (a stray reader of another type never matches)."""
    infos = own(node.get_subscriptions_info_by_topic(topic), declared_type(topic, NAMESPACE, u_type))
    return sum(1 for i in infos if i.node_name != LIVE_VIEW_NODE)


def _subscriber_nodes(node, topic: str) -> str:
    """Who the supervisor's graph shows reading `topic` (for a not-ready message that explains itself)."""
    names = sorted(f"{i.node_namespace.rstrip('/')}/{i.node_name}"
                   for i in node.get_subscriptions_info_by_topic(topic))
    return ", ".join(names) or "none"
