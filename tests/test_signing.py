"""MAVLink 2 signing: key formats and sources, and the autopilot-side policy over loopback UDP."""

from __future__ import annotations

import hashlib
import socket
import time
from dataclasses import replace

import pytest

from companion.errors import ConfigError
from companion.mavlink_env import mavlink, mavutil
from companion.service_config import SigningConfig
from companion.signing import (
    PROTECTED_MESSAGES,
    apply_signing,
    autopilot_policy,
    load_key,
    parse_key,
    signing_status,
)

KEY = bytes(range(1, 33))
OTHER_KEY = bytes(range(101, 133))


# -- key formats ------------------------------------------------------------------------------
def test_key_formats():
    assert parse_key(KEY) == KEY
    assert parse_key(KEY.hex().encode() + b"\n") == KEY
    assert parse_key(KEY.hex().upper().encode(), "hex") == KEY
    assert parse_key(b"correct horse\n") == hashlib.sha256(b"correct horse").digest()
    assert (
        parse_key(KEY.hex().encode(), "passphrase") == hashlib.sha256(KEY.hex().encode()).digest()
    )
    assert parse_key(KEY, "raw") == KEY


@pytest.mark.parametrize(
    ("data", "fmt", "message"),
    [
        (b"abc", "raw", "exactly 32 bytes"),
        (b"zz" * 32, "hex", "64 hexadecimal digits"),
        (b"\n", "auto", "passphrase is empty"),
        (bytes(32), "auto", "all-zero key"),
        (b"00" * 32, "hex", "all-zero key"),
    ],
)
def test_bad_keys_are_refused_naming_the_key(data, fmt, message):
    with pytest.raises(ConfigError, match=message) as exc:
        parse_key(data, fmt)
    assert exc.value.field == "signing.key_file"


def test_key_from_file_and_from_credential(tmp_path):
    (tmp_path / "k.hex").write_text(KEY.hex())
    cfg = SigningConfig(enabled=True, key_file=str(tmp_path / "k.hex"))
    assert load_key(cfg, env={}) == KEY
    creds = tmp_path / "creds"
    creds.mkdir()
    (creds / "mavlink-signing-key").write_bytes(KEY)
    cfg = SigningConfig(enabled=True)
    assert load_key(cfg, env={"CREDENTIALS_DIRECTORY": str(creds)}) == KEY


def test_missing_key_names_the_source(tmp_path):
    with pytest.raises(ConfigError, match="CREDENTIALS_DIRECTORY is not set") as exc:
        load_key(SigningConfig(enabled=True), env={})
    assert exc.value.field == "signing.credential_name"
    with pytest.raises(ConfigError, match="cannot read the signing key") as exc:
        load_key(SigningConfig(enabled=True, key_file=str(tmp_path / "nope")), env={})
    assert exc.value.field == "signing.key_file"
    with pytest.raises(ConfigError, match="cannot read"):
        load_key(replace(SigningConfig(enabled=True)), env={"CREDENTIALS_DIRECTORY": str(tmp_path)})


def test_config_validation():
    with pytest.raises(ConfigError, match="signing.link_id"):
        SigningConfig(link_id=300).validate()
    with pytest.raises(ConfigError, match="signing.credential_name"):
        SigningConfig(credential_name="../etc/passwd").validate()
    with pytest.raises(ConfigError, match="set key_file or credential_name"):
        SigningConfig(enabled=True, credential_name="").validate()


# -- the policy over loopback ------------------------------------------------------------------
def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def autopilot():
    """A receiving pymavlink endpoint with the SITL's signing policy."""
    port = _free_port()
    conn = mavutil.mavlink_connection(
        f"udpin:127.0.0.1:{port}", source_system=1, source_component=1
    )
    counters = autopilot_policy(conn, KEY, link_id=0)
    yield conn, port, counters
    conn.close()


def _sender(port: int, key: bytes | None, link_id: int = 3):
    conn = mavutil.mavlink_connection(
        f"udpout:127.0.0.1:{port}", source_system=1, source_component=191
    )
    if key is not None:
        apply_signing(conn, key, link_id)
    return conn


def _send_batch(conn) -> None:
    conn.mav.heartbeat_send(
        mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0
    )
    conn.mav.set_actuator_control_target_send(0, 0, 1, 1, [0.5] * 4 + [0.0] * 4)
    conn.mav.command_long_send(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)


def _receive(conn, n_expected_total: int, timeout: float = 3.0) -> list[str]:
    got: list[str] = []
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        m = conn.recv_match(blocking=True, timeout=0.1)
        if m is not None:
            got.append(m.get_type())
        s = conn.mav.signing
        if s.goodsig_count + s.unsigned_count + s.reject_count >= n_expected_total:
            break
    return got


def test_unsigned_actuator_and_command_rejected(autopilot):
    conn, port, counters = autopilot
    tx = _sender(port, None)
    _send_batch(tx)
    got = _receive(conn, 3)
    tx.close()
    assert "HEARTBEAT" in got
    assert "SET_ACTUATOR_CONTROL_TARGET" not in got and "COMMAND_LONG" not in got
    assert counters.unsigned_rejected == 2 and counters.bad_signature_rejected == 0
    assert counters.by_message == {"SET_ACTUATOR_CONTROL_TARGET": 1, "COMMAND_LONG": 1}
    assert signing_status(conn)["rejected"] == 2


def test_wrongly_signed_messages_rejected(autopilot):
    conn, port, counters = autopilot
    tx = _sender(port, OTHER_KEY)
    _send_batch(tx)
    got = _receive(conn, 3)
    tx.close()
    assert "SET_ACTUATOR_CONTROL_TARGET" not in got and "COMMAND_LONG" not in got
    assert counters.bad_signature_rejected == 2 and counters.unsigned_rejected == 0
    assert signing_status(conn)["bad_signatures"] == 3


def test_correctly_signed_messages_accepted(autopilot):
    conn, port, counters = autopilot
    tx = _sender(port, KEY)
    _send_batch(tx)
    got = _receive(conn, 3)
    tx.close()
    assert {"HEARTBEAT", "SET_ACTUATOR_CONTROL_TARGET", "COMMAND_LONG"} <= set(got)
    assert counters.rejected == 0
    assert signing_status(conn)["good_signatures"] == 3


def test_protected_set_covers_what_moves_the_vehicle():
    for name in ("SET_ACTUATOR_CONTROL_TARGET", "COMMAND_LONG", "COMMAND_INT", "SET_MODE"):
        assert getattr(mavlink, f"MAVLINK_MSG_ID_{name}") in PROTECTED_MESSAGES
    assert mavlink.MAVLINK_MSG_ID_HEARTBEAT not in PROTECTED_MESSAGES


def test_bare_mavlink_objects_as_the_sitl_uses_them():
    """The SITL's links are bare ``MAVLink`` objects: the same policy applies to them."""
    ap = mavlink.MAVLink(None, 1, 1)
    ap.robust_parsing = True  # as the SITL's links: a rejected frame becomes BAD_DATA
    counters = autopilot_policy(ap, KEY)
    good = mavlink.MAVLink(None, 1, 191)
    apply_signing(good, KEY, 2)
    bad = mavlink.MAVLink(None, 1, 191)
    apply_signing(bad, OTHER_KEY, 2)
    plain = mavlink.MAVLink(None, 1, 191)
    got = []
    for sender in (good, bad, plain):
        msg = sender.set_actuator_control_target_encode(0, 0, 1, 1, [0.5] * 8)
        got += [m.get_type() for m in ap.parse_buffer(msg.pack(sender)) or []]
    assert got == ["SET_ACTUATOR_CONTROL_TARGET", "BAD_DATA", "BAD_DATA"]
    assert counters.bad_signature_rejected == 1 and counters.unsigned_rejected == 1
    assert signing_status(ap)["good_signatures"] == 1


# -- sitl serve --signing-key (a separate process on loopback) ----------------------------------
def _ack_for(sock: socket.socket, parser, command: int, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        sock.settimeout(max(0.01, deadline - time.monotonic()))
        try:
            data = sock.recv(65536)
        except TimeoutError:
            break
        for m in parser.parse_buffer(data) or []:
            if m.get_type() == "COMMAND_ACK" and m.command == command:
                return True
    return False


@pytest.mark.slow
def test_sitl_rejects_unsigned_and_wrongly_signed_commands(tmp_path):
    from tests.e2e_helpers import Proc, free_udp_ports, wait_for

    key_file = tmp_path / "key.hex"
    key_file.write_text(KEY.hex() + "\n")
    bind, target = free_udp_ports(2)
    ready = tmp_path / "ready.json"
    args = ["-m", "sitl", "serve", "--quiet", "--no-gcs", "--no-mocap", "--signing-key",
            str(key_file), "--offboard-bind", f"127.0.0.1:{bind}",
            "--offboard-target", f"127.0.0.1:{target}", "--ready-file", str(ready)]  # fmt: skip
    sitl = Proc(args, tmp_path / "sitl.out")
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.bind(("127.0.0.1", target))  # where the SITL sends: we are its peer
        assert wait_for(ready.exists, 20.0), sitl.output()
        cmd = mavlink.MAV_CMD_REQUEST_MESSAGE
        parser = mavlink.MAVLink(None)
        parser.robust_parsing = True
        results = {}
        for name, key in (("unsigned", None), ("wrong key", OTHER_KEY), ("right key", KEY)):
            mav = mavlink.MAVLink(None, 1, 191)
            if key is not None:
                apply_signing(mav, key, 7)
            for _ in range(3):
                msg = mav.command_long_encode(1, 1, cmd, 0, 148, 0, 0, 0, 0, 0, 0)
                sock.sendto(msg.pack(mav), ("127.0.0.1", bind))
                act = mav.set_actuator_control_target_encode(0, 0, 1, 1, [0.0] * 8)
                sock.sendto(act.pack(mav), ("127.0.0.1", bind))
            results[name] = _ack_for(sock, parser, cmd, 1.5)
        assert results == {"unsigned": False, "wrong key": False, "right key": True}
    finally:
        sock.close()
        code = sitl.stop()
    out = sitl.log_path.read_text(errors="replace")
    assert code == 0, out
    assert "signing on offboard: rejected 6 unsigned, 6 badly signed" in out, out
    assert "'SET_ACTUATOR_CONTROL_TARGET': 6" in out and "'COMMAND_LONG': 6" in out


@pytest.mark.slow
def test_companion_flies_normally_with_the_right_key(tmp_path):
    from tests.e2e_helpers import start_flight

    key_file = tmp_path / "key.txt"
    key_file.write_text("a passphrase, hashed with SHA-256 as MAVProxy does\n")
    f = start_flight(
        tmp_path,
        lockstep=True,
        sitl_flags=("--signing-key", str(key_file)),
        companion_tables={"signing": {"enabled": True, "key_file": str(key_file)}},
    )
    try:
        status = f.wait_status(lambda s: s["mode"] == "hold" and s["armed"], 60.0)
        assert status["offboard"]
    finally:
        f.stop()
    out = f.sitl.log_path.read_text(errors="replace")
    assert "signing on offboard: rejected 0 unsigned, 0 badly signed" in out, out
    assert "MAVLink 2 signing on" in f.companion.log_path.read_text(errors="replace")
