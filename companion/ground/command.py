"""``ground command``: one command to one vehicle through its Zenoh queryable, and the reply.

Commands are the JSON objects of :mod:`companion.core.commands`, given as words or as one JSON
object (:func:`companion.io.command_words.command_from_words`, which checks them with the
vehicle's own parser before sending).  An unauthorized station gets no reply at all: the
vehicle's Zenoh access control drops the query (and never even declares the queryable to that
station).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

from companion.telemetry.messages import COMMAND_TOPIC, SchemaError, decode, key_expr

EXIT_OK, EXIT_REFUSED, EXIT_NO_REPLY = 0, 1, 3


@dataclass
class CommandResult:
    replies: list[dict]
    errors: list[str]

    @property
    def exit_code(self) -> int:
        if self.replies:
            return EXIT_OK if all(r.get("ok") for r in self.replies) else EXIT_REFUSED
        return EXIT_REFUSED if self.errors else EXIT_NO_REPLY


def send_command(
    session: Any, prefix: str, vehicle: str, obj: dict, timeout: float = 3.0
) -> CommandResult:
    """Query ``<prefix>/<vehicle>/command`` with ``obj``; collect the replies."""
    import zenoh

    replies, errors = [], []
    key = key_expr(prefix, vehicle, COMMAND_TOPIC)
    for reply in session.get(
        key,
        payload=json.dumps(obj).encode(),
        encoding=zenoh.Encoding.APPLICATION_JSON,
        target=zenoh.QueryTarget.ALL,
        timeout=timeout,
    ):
        if reply.ok is not None:
            try:
                replies.append(decode(reply.ok.payload.to_bytes()))
            except SchemaError as exc:
                errors.append(f"unreadable reply: {exc}")
        else:
            errors.append(_error_text(reply.err.payload.to_bytes()))
    return CommandResult(replies, errors)


def _error_text(payload: bytes) -> str:
    try:
        msg = decode(payload)
        return str(msg.get("message", msg))
    except SchemaError:
        return payload[:200].decode("utf-8", "replace")
