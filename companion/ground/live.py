"""``ground live``: every vehicle's Zenoh telemetry on a Foxglove WebSocket server.

Foxglove (or Lichtblick) connects to ``ws://127.0.0.1:8765`` (the default; ``--address``
changes it) and sees the channels of an MCAP recording (:mod:`companion.logs.mcap_log`):
``/<vid>/<topic>`` for each telemetry topic, with its JSON schema, and the derived Foxglove
channels ``tf``, ``setpoint`` and ``log``.  Each message is republished as it arrives
(log time = receipt); a payload that is not a telemetry message is counted in ``bad`` and
dropped.  The server is read-only: it offers no client publishing, parameters or services, so
commands stay on the vehicle's authorized Zenoh queryable.  The vehicle never waits for it:
the ground is one more Zenoh subscriber.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any

from companion.logs.mcap_log import (
    channel_topic,
    derived_messages,
    ns_of,
    schema_for,
    schema_name,
)
from companion.logs.state_log import json_bytes
from companion.telemetry.messages import SchemaError, decode, split_key

DEFAULT_LISTEN = "127.0.0.1:8765"


def parse_listen(text: str) -> tuple[str, int]:
    """``HOST:PORT`` -> (host, port); ValueError naming what is wrong."""
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"--address {text!r}: expected HOST:PORT, e.g. {DEFAULT_LISTEN}")
    return host, int(port)


@dataclass
class LiveBridge:
    """Zenoh samples -> Foxglove channels of one ``foxglove.Context`` (created on first use)."""

    context: Any
    channels: dict[str, Any] = field(default_factory=dict)
    messages: int = 0
    bad: int = 0

    def _channel(self, topic: str, schema: str) -> Any:
        ch = self.channels.get(topic)
        if ch is None:
            import foxglove

            data = json.dumps(schema_for(schema)).encode()
            ch = self.channels[topic] = foxglove.Channel(
                topic,
                schema=foxglove.Schema(name=schema, encoding="jsonschema", data=data),
                message_encoding="json",
                context=self.context,
            )
        return ch

    def publish(self, key: str, payload: bytes, rx: float) -> None:
        """One received sample (``rx``: receipt, Unix s) on its channel and derived ones."""
        parts = split_key(key)
        try:
            if parts is None:
                raise SchemaError(f"key {key!r}")
            msg = decode(payload)
        except SchemaError:
            self.bad += 1
            return
        vid, topic = parts[1], parts[2]
        log_ns = ns_of(rx)
        self._channel(channel_topic(vid, topic), schema_name(topic)).log(
            bytes(payload), log_time=log_ns
        )
        self.messages += 1
        for dtopic, dmsg in derived_messages(vid, topic, msg):
            self._channel(channel_topic(vid, dtopic), schema_name(dtopic)).log(
                json_bytes(dmsg), log_time=log_ns
            )
            self.messages += 1

    def close(self) -> None:
        for ch in self.channels.values():
            ch.close()
        self.channels.clear()


def start_live_server(listen: str = DEFAULT_LISTEN, name: str = "adaptive-flight"):
    """A Foxglove WebSocket server on ``listen`` and a bridge feeding it: (server, bridge).
    Port 0 picks a free port (``server.port`` says which)."""
    host, port = parse_listen(listen)
    try:
        import foxglove
    except ImportError:
        raise RuntimeError(
            "ground live needs foxglove-sdk: pip install 'adaptive-flight[foxglove]'"
        ) from None
    context = foxglove.Context()
    server = foxglove.start_server(name=name, host=host, port=port, context=context)
    return server, LiveBridge(context)
