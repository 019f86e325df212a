"""A node's message authentication: the key from its environment, signers for what it publishes,
verifiers for what it takes from the graph's own nodes (glyco_ros.message_auth does the MAC).

The key reaches a node only as a file path in $GLYCO_GUARD_KEY_FILE (never on a command line or in
a parameter file, both of which end up in logs and the run folder). Without one the node refuses
to start unless $GLYCO_GUARD_AUTH=off says otherwise; then it says so in its log (a WARN line) and
in its diagnostics (`auth: OFF ...`).
"""
from __future__ import annotations

from typing import Optional

from diagnostic_msgs.msg import KeyValue

from glyco_ros.message_auth import AuthSettings, KeyFileError, Signer, Verifier, settings_from_env


class NodeAuth:
    def __init__(self, node, settings: Optional[AuthSettings] = None) -> None:
        try:
            self.settings = settings if settings is not None else settings_from_env()
        except KeyFileError as exc:
            raise SystemExit(f"{node.get_name()}: message authentication: {exc}") from None
        self._node = node
        if self.settings.enabled:
            node.get_logger().info(f"message authentication on ({self.settings.source})")
        else:
            node.get_logger().warning(f"MESSAGE AUTHENTICATION OFF ({self.settings.source}): any "
                                      "process on the domain can pose as this run's nodes")

    @property
    def describe(self) -> str:
        """For diagnostics: 'on' or 'OFF (<why>)' (never the key or its path)."""
        return "on" if self.settings.enabled else f"OFF ({self.settings.source})"

    def signer(self, publisher):
        """publish(msg) for `publisher` that tags msg first (plain publish when auth is off)."""
        if not self.settings.enabled:
            return publisher.publish
        s = Signer(self.settings.key, self._node.get_fully_qualified_name(), publisher.topic_name)

        def publish(msg) -> None:
            publisher.publish(s.sign(msg, KeyValue))
        return publish

    def verifier(self, topic: str, sender: str):
        """A PinnedSubscription `authenticate` for messages `sender` (a FQN) publishes on `topic`
        (as this node names it); None when auth is off."""
        if not self.settings.enabled:
            return None
        return Verifier(self.settings.key, sender, self._node.resolve_topic_name(topic),
                        self.settings.max_age_s).check
