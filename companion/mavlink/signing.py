"""MAVLink 2 message signing on the autopilot link.

The secret is 32 bytes.  Where it comes from (``[signing]``, see
:class:`SigningConfig`): ``key_file``, or else the systemd credential
``$CREDENTIALS_DIRECTORY/<credential_name>`` (``LoadCredential=`` in the unit, so the key file
can stay readable by root only).  Its format (``key_format``):

* ``raw`` -- exactly 32 bytes;
* ``hex`` -- 64 hexadecimal digits (surrounding white space ignored);
* ``passphrase`` -- any text; the key is SHA-256 of its UTF-8 bytes without the trailing
  newline, as MAVProxy's ``signing setup <passphrase>`` derives it;
* ``auto`` (default) -- hex if it is 64 hex digits, else raw if it is exactly 32 bytes, else a
  passphrase.

An all-zero key is refused: PX4 treats it as "signing disabled".  :func:`apply_signing` turns
signing on in pymavlink (the ``MAVLink`` object's ``signing`` state) and replaces pymavlink's
signature check by :func:`verify_signature`, which checks the signature *before* it looks at or
stores the stream's timestamp: pymavlink's own ``MAVLink.check_signature`` stores the timestamp
of every frame first, so one frame with a wrong signature and a far-future timestamp made every
genuine frame of that stream (link id, system, component) after it "old" and refused.  Incoming
messages whose signature is missing or wrong are passed to the ``allow_unsigned_callback``,
which decides by message id.  :func:`autopilot_policy` is the SITL's (and a careful
autopilot's) choice: every message is accepted unsigned except those that move the vehicle
(:data:`PROTECTED_MESSAGES`), which are rejected and counted in :class:`SigningCounters`.
:class:`SignedAutopilotLink` is the companion's: nothing unsigned by default
(``signing.allow_unsigned_in = false``); with it on, still nothing the link acts on
(:data:`companion.autopilot.mavlink_link.HANDLED_MESSAGES`: HEARTBEAT, ATTITUDE, COMMAND_ACK, ...).
"""

from __future__ import annotations

import functools
import hashlib
import hmac
import os
import re
import stat
import struct
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from companion.core.errors import ConfigError
from companion.mavlink.env import mavlink

_CREDENTIAL_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]{0,254}")


@dataclass(frozen=True)
class SigningConfig:
    """MAVLink 2 message signing on the autopilot link (:mod:`companion.mavlink.signing`).

    The 32-byte secret comes from ``key_file`` or, when that is empty, from the systemd
    credential ``credential_name`` (``$CREDENTIALS_DIRECTORY/<name>``, ``LoadCredential=``).
    ``key_format``: ``raw`` (32 bytes), ``hex`` (64 hex digits), ``passphrase`` (SHA-256 of
    the text, as MAVProxy's ``signing setup``) or ``auto`` (hex, else raw if 32 bytes, else
    passphrase).  ``allow_unsigned_in``: accept unsigned messages of the autopilot that the
    link does not act on (for the tlog); HEARTBEAT, ATTITUDE, COMMAND_ACK and the others it
    acts on are never accepted without a valid signature.
    """

    enabled: bool = False
    key_file: str = ""
    credential_name: str = "mavlink-signing-key"
    key_format: Literal["auto", "raw", "hex", "passphrase"] = "auto"
    link_id: int = 1
    allow_unsigned_in: bool = False

    def validate(self, prefix: str = "signing") -> None:
        if not (0 <= self.link_id <= 255):
            raise ConfigError(f"{prefix}.link_id", f"must be in 0..255, got {self.link_id}")
        if self.credential_name and not _CREDENTIAL_NAME.fullmatch(self.credential_name):
            raise ConfigError(
                f"{prefix}.credential_name",
                "must be a file name of letters, digits, '.', '_', '-', "
                f"got {self.credential_name!r}",
            )
        if self.enabled and not (self.key_file or self.credential_name):
            raise ConfigError(
                f"{prefix}.key_file", "signing is enabled: set key_file or credential_name"
            )


KEY_BYTES = 32
_HEX_KEY = re.compile(rb"\s*([0-9a-fA-F]{64})\s*")

#: Messages that move the vehicle: never accepted without a valid signature when signing is on.
PROTECTED_MESSAGES = frozenset(
    {
        mavlink.MAVLINK_MSG_ID_SET_ACTUATOR_CONTROL_TARGET,
        mavlink.MAVLINK_MSG_ID_COMMAND_LONG,
        mavlink.MAVLINK_MSG_ID_COMMAND_INT,
        mavlink.MAVLINK_MSG_ID_SET_MODE,
        mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED,
        mavlink.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET,
        mavlink.MAVLINK_MSG_ID_MANUAL_CONTROL,
        mavlink.MAVLINK_MSG_ID_PARAM_SET,
        mavlink.MAVLINK_MSG_ID_SETUP_SIGNING,
    }
)


def parse_key(data: bytes, key_format: str = "auto", where: str = "signing.key_file") -> bytes:
    """The 32-byte secret from the contents of a key file (see the module docstring)."""
    hex_match = _HEX_KEY.fullmatch(data)
    if key_format == "hex" or (key_format == "auto" and hex_match):
        if not hex_match:
            raise ConfigError(where, "must hold 64 hexadecimal digits (key_format = 'hex')")
        key = bytes.fromhex(hex_match.group(1).decode())
    elif key_format == "raw" or (key_format == "auto" and len(data) == KEY_BYTES):
        if len(data) != KEY_BYTES:
            raise ConfigError(where, f"must be exactly {KEY_BYTES} bytes, got {len(data)}")
        key = bytes(data)
    elif key_format in ("passphrase", "auto"):
        text = data.rstrip(b"\r\n")
        if not text:
            raise ConfigError(where, "the passphrase is empty")
        key = hashlib.sha256(text).digest()
    else:
        raise ConfigError("signing.key_format", f"unknown key format {key_format!r}")
    if not any(key):
        raise ConfigError(where, "an all-zero key means 'signing disabled'; use a real key")
    return key


def key_path(cfg: Any, env: Mapping[str, str] | None = None) -> tuple[Path, str]:
    """Where the key is read from, and the config key to name in errors."""
    if cfg.key_file:
        return Path(cfg.key_file), "signing.key_file"
    env = os.environ if env is None else env
    creds = env.get("CREDENTIALS_DIRECTORY", "")
    if not creds:
        raise ConfigError(
            "signing.credential_name",
            "signing.key_file is empty and $CREDENTIALS_DIRECTORY is not set "
            "(add LoadCredential= to the unit, or set key_file)",
        )
    return Path(creds) / cfg.credential_name, "signing.credential_name"


#: the largest key file read (a passphrase of a few kB at most; a raw or hex key is 32 / 64)
MAX_KEY_FILE_BYTES = 4096


def read_key_file(path: Path, where: str) -> bytes:
    """The bytes of the key file ``path``: a regular file of at most
    :data:`MAX_KEY_FILE_BYTES` (a device, a pipe or a directory is refused before it is
    opened, so it can neither block nor be read forever); ConfigError naming ``where``."""
    try:
        st = path.stat()
        if not stat.S_ISREG(st.st_mode):
            raise ConfigError(where, f"the signing key {path} is not a regular file")
        with path.open("rb") as fh:
            data = fh.read(MAX_KEY_FILE_BYTES + 1)
    except OSError as exc:
        why = exc.strerror or exc
        raise ConfigError(where, f"cannot read the signing key {path}: {why}") from None
    if len(data) > MAX_KEY_FILE_BYTES:
        raise ConfigError(where, f"the signing key {path} is too large "
                          f"(> {MAX_KEY_FILE_BYTES} bytes)")  # fmt: skip
    return data


def load_key(cfg: Any, env: Mapping[str, str] | None = None) -> bytes:
    """Read the key configured in ``cfg`` (a :class:`SigningConfig`, :func:`read_key_file`);
    errors name the key."""
    path, where = key_path(cfg, env)
    return parse_key(read_key_file(path, where), cfg.key_format, where)


@dataclass
class SigningCounters:
    """Messages refused for a missing or a wrong signature, by message name."""

    unsigned_rejected: int = 0
    bad_signature_rejected: int = 0
    accepted_unsigned: int = 0
    by_message: dict[str, int] = field(default_factory=dict)

    @property
    def rejected(self) -> int:
        return self.unsigned_rejected + self.bad_signature_rejected


def was_bad_signature(mav: Any, seen: list[int]) -> bool:
    """In an ``allow_unsigned_callback``: True if the message being decided had a wrong
    signature, False if it had none.  pymavlink calls the callback for both, right after
    counting a wrong one in ``signing.badsig_count``; ``seen`` holds the count last seen."""
    bad = mav.signing.badsig_count > seen[0]
    seen[0] = mav.signing.badsig_count
    return bad


def message_policy(
    protected: Iterable[int] = PROTECTED_MESSAGES, counters: SigningCounters | None = None
) -> Callable[[Any, int], bool]:
    """An ``allow_unsigned_callback``: accept any message id except ``protected``.

    pymavlink calls it for an unsigned message and for one whose signature failed
    (:func:`was_bad_signature` tells the two apart).
    """
    blocked = frozenset(protected)
    stats = SigningCounters() if counters is None else counters
    seen_bad = [0]

    def allow(mav: Any, msg_id: int) -> bool:
        bad = was_bad_signature(mav, seen_bad)
        if msg_id not in blocked:
            stats.accepted_unsigned += 1
            return True
        if bad:
            stats.bad_signature_rejected += 1
        else:
            stats.unsigned_rejected += 1
        name = mavlink.mavlink_map[msg_id].msgname if msg_id in mavlink.mavlink_map else msg_id
        stats.by_message[str(name)] = stats.by_message.get(str(name), 0) + 1
        return False

    allow.counters = stats  # type: ignore[attr-defined]
    return allow


SIGNING_EPOCH = 1420070400  # 2015-01-01 UTC: MAVLink signing timestamps count 10 us from it


def signing_timestamp(now: float | None = None) -> int:
    """The MAVLink signing timestamp for wall time ``now`` (10 us units since 2015)."""
    t = time.time() if now is None else now
    return int(max(t - SIGNING_EPOCH, 0.0) * 100_000)


def _callback(allow_unsigned: bool | Callable[[Any, int], bool]) -> Callable[[Any, int], bool]:
    if callable(allow_unsigned):
        return allow_unsigned
    accept = bool(allow_unsigned)

    def callback(mav: Any, msg_id: int) -> bool:
        return accept

    return callback


_SIGNATURE_LEN = 6  # the first 48 bits of SHA-256(key + frame up to and with the timestamp)
_TIMESTAMP = struct.Struct("<IH")  # 48-bit timestamp, 10 us since 2015, after the link id
#: a new stream's first timestamp may be this far behind the receiver's clock (10 us): a minute
NEW_STREAM_SLACK = 6_000_000


def verify_signature(mav: Any, msgbuf: bytes | bytearray, src_system: int,
                     src_component: int) -> bool:  # fmt: skip
    """The signature check of a signed MAVLink 2 frame ``msgbuf`` received by ``mav`` (a
    pymavlink ``MAVLink``), in the order of the MAVLink C library: the signature first, and only
    a frame whose signature is right may touch the signing state.

    The frame is refused if its signature is wrong, if its timestamp is not newer than the last
    one of its stream (link id, ``src_system``, ``src_component``: a replay), or, for a stream
    not seen before, if it is more than :data:`NEW_STREAM_SLACK` behind the receiver's
    timestamp.  An accepted frame sets its stream's timestamp and moves the receiver's own
    (the next outgoing timestamp) up to it, as pymavlink does.  Returns True if accepted."""
    s = mav.signing
    key = s.secret_key
    if key is None or len(msgbuf) < mavlink.MAVLINK_SIGNATURE_BLOCK_LEN:
        return False
    digest = hashlib.sha256(key)
    digest.update(msgbuf[:-_SIGNATURE_LEN])
    if not hmac.compare_digest(digest.digest()[:_SIGNATURE_LEN], bytes(msgbuf[-_SIGNATURE_LEN:])):
        return False
    link_id = msgbuf[-mavlink.MAVLINK_SIGNATURE_BLOCK_LEN]
    low, high = _TIMESTAMP.unpack_from(msgbuf, len(msgbuf) - _SIGNATURE_LEN - _TIMESTAMP.size)
    timestamp = low | high << 32
    stream = (link_id, src_system, src_component)
    last = s.stream_timestamps.get(stream)
    if last is not None:
        if timestamp <= last:
            return False
    elif timestamp + NEW_STREAM_SLACK < s.timestamp:
        return False
    s.stream_timestamps[stream] = timestamp
    s.timestamp = max(s.timestamp, timestamp)
    return True


def apply_signing(
    conn: Any,
    key: bytes,
    link_id: int,
    allow_unsigned: bool | Callable[[Any, int], bool] = True,
) -> Callable[[Any, int], bool]:
    """Sign everything ``conn`` sends; check what it receives with :func:`verify_signature`.

    ``conn`` is a pymavlink ``mavfile`` (its ``mav``) or a bare ``MAVLink`` protocol object.
    ``allow_unsigned``: True accepts unsigned (and wrongly signed) incoming messages, False
    refuses them all, or a callback deciding by message id (:func:`message_policy`).
    """
    if len(key) != KEY_BYTES:
        raise ValueError(f"signing key must be {KEY_BYTES} bytes, got {len(key)}")
    callback = _callback(allow_unsigned)
    mav = getattr(conn, "mav", conn)
    state = mav.signing
    state.secret_key = key
    state.sign_outgoing = True
    state.allow_unsigned_callback = callback
    state.link_id = link_id
    state.timestamp = signing_timestamp()
    # pymavlink's decode calls self.check_signature: the instance attribute takes its place
    mav.check_signature = functools.partial(verify_signature, mav)
    return callback


def autopilot_policy(conn: Any, key: bytes, link_id: int = 0) -> SigningCounters:
    """Signing as the SITL applies it: unsigned/badly signed :data:`PROTECTED_MESSAGES` are
    rejected; returns the counters of what was rejected.  ``conn``: see :func:`apply_signing`."""
    policy = message_policy()
    apply_signing(conn, key, link_id, policy)
    return policy.counters  # type: ignore[attr-defined]


def signing_status(conn: Any) -> dict[str, int]:
    """pymavlink's own signing counters of a mavfile or MAVLink object (logs, telemetry)."""
    s = conn.mav.signing if hasattr(conn, "mav") else conn.signing
    return {
        "signed_received": s.sig_count,
        "good_signatures": s.goodsig_count,
        "bad_signatures": s.badsig_count,
        "accepted_unsigned": s.unsigned_count,
        "rejected": s.reject_count,
    }
