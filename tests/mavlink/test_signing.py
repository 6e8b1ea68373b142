"""MAVLink 2 signing: key formats and sources, and the autopilot-side policy over loopback UDP."""

from __future__ import annotations

import hashlib
import os
import socket
import time
from dataclasses import replace
from pathlib import Path

import pytest

from companion.core.errors import ConfigError
from companion.mavlink.env import mavlink, mavutil
from companion.mavlink.signing import (
    PROTECTED_MESSAGES,
    apply_signing,
    autopilot_policy,
    load_key,
    parse_key,
    signing_status,
    signing_timestamp,
)
from companion.service.config import SigningConfig
from lab.harness import free_udp_port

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


@pytest.mark.parametrize("special", ["/dev/zero", "fifo", "directory"])
def test_a_key_file_that_is_not_a_regular_file_is_refused_without_reading_it(tmp_path, special):
    """/dev/zero as the key file made check-config and run read forever; a named pipe would
    block them on its open."""
    path = {"/dev/zero": Path("/dev/zero"), "fifo": tmp_path / "fifo", "directory": tmp_path}[
        special
    ]
    if special == "fifo":
        os.mkfifo(path)
    with pytest.raises(ConfigError, match="not a regular file") as exc:
        load_key(SigningConfig(enabled=True, key_file=str(path)), env={})
    assert exc.value.field == "signing.key_file" and str(path) in str(exc.value)


def test_an_oversized_key_file_is_refused(tmp_path):
    (tmp_path / "big").write_bytes(b"x" * 100_000)
    with pytest.raises(ConfigError, match="too large") as exc:
        load_key(SigningConfig(enabled=True, key_file=str(tmp_path / "big")), env={})
    assert exc.value.field == "signing.key_file"


def test_config_validation():
    with pytest.raises(ConfigError, match="signing.link_id"):
        SigningConfig(link_id=300).validate()
    with pytest.raises(ConfigError, match="signing.credential_name"):
        SigningConfig(credential_name="../etc/passwd").validate()
    with pytest.raises(ConfigError, match="set key_file or credential_name"):
        SigningConfig(enabled=True, credential_name="").validate()


# -- the policy over loopback ------------------------------------------------------------------
@pytest.fixture
def autopilot():
    """A receiving pymavlink endpoint with the SITL's signing policy."""
    port = free_udp_port()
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
    """Unsigned and wrongly signed commands are refused, and the wrong key's far-future
    timestamp does not make the right key's frames 'old' afterwards."""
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
            if key is OTHER_KEY:  # the same stream as the right key's, a year ahead
                mav.signing.timestamp = signing_timestamp(time.time() + 3.0e7)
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


# -- one wrongly signed frame must not change the signing state ---------------------------------
def _forged(mav_ids: tuple[int, int], link_id: int, seconds_ahead: float = 3.0e7):
    """A sender with the same ids and link id as a genuine one, a random key and a clock far
    in the future: its frames fail the signature check."""
    forger = mavlink.MAVLink(None, *mav_ids)
    apply_signing(forger, bytes(range(200, 232)), link_id)
    forger.signing.timestamp = signing_timestamp(time.time() + seconds_ahead)
    return forger


def test_a_wrongly_signed_future_frame_does_not_lock_out_the_genuine_sender():
    """pymavlink's check_signature stored the stream's timestamp before it checked the
    signature: one forged frame with a far-future timestamp made every genuine frame after it
    'old' (the SITL lost its setpoints).  The signature is checked first now."""
    ap = mavlink.MAVLink(None, 1, 1)
    ap.robust_parsing = True
    counters = autopilot_policy(ap, KEY)
    genuine = mavlink.MAVLink(None, 1, 191)
    apply_signing(genuine, KEY, 3)
    forger = _forged((1, 191), 3)

    def setpoint(sender):
        msg = sender.set_actuator_control_target_encode(0, 0, 1, 1, [0.5] * 8)
        return [m.get_type() for m in ap.parse_buffer(msg.pack(sender)) or []]

    assert setpoint(genuine) == ["SET_ACTUATOR_CONTROL_TARGET"]
    assert setpoint(forger) == ["BAD_DATA"]
    assert setpoint(genuine) == ["SET_ACTUATOR_CONTROL_TARGET"]  # still accepted
    assert counters.bad_signature_rejected == 1
    before = dict(ap.signing.stream_timestamps)
    for link_id in range(256):  # a forged frame per link id: no state for any of them
        setpoint(_forged((7, 7), link_id))
    assert ap.signing.stream_timestamps == before
    assert ap.signing.timestamp < signing_timestamp(time.time() + 60.0)


def test_replayed_and_old_genuine_frames_are_still_refused():
    ap = mavlink.MAVLink(None, 1, 1)
    ap.robust_parsing = True
    counters = autopilot_policy(ap, KEY)
    genuine = mavlink.MAVLink(None, 1, 191)
    apply_signing(genuine, KEY, 3)
    frames = [
        genuine.set_actuator_control_target_encode(0, 0, 1, 1, [0.1 * i] * 8).pack(genuine)
        for i in range(3)
    ]
    got = [m.get_type() for f in (frames[1], frames[0], frames[1], frames[2])
           for m in ap.parse_buffer(f) or []]  # fmt: skip
    assert got == ["SET_ACTUATOR_CONTROL_TARGET", "BAD_DATA", "BAD_DATA",
                   "SET_ACTUATOR_CONTROL_TARGET"]  # fmt: skip
    assert counters.bad_signature_rejected == 2
    # a new stream a minute or more behind the receiver's clock is a replay too
    stale = mavlink.MAVLink(None, 1, 191)
    apply_signing(stale, KEY, 9)
    stale.signing.timestamp = ap.signing.timestamp - 7_000_000
    msg = stale.set_actuator_control_target_encode(0, 0, 1, 1, [0.0] * 8)
    assert [m.get_type() for m in ap.parse_buffer(msg.pack(stale))] == ["BAD_DATA"]


# -- the companion's side: SignedAutopilotLink ------------------------------------------------
class SignedAutopilot:
    """The autopilot's end of a signed UDP link under test (ids 1/1, its own link id)."""

    def __init__(self, port: int, key: bytes | None = KEY, link_id: int = 0) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.dest = ("127.0.0.1", port)
        self.mav = mavlink.MAVLink(None, 1, 1)
        if key is not None:
            apply_signing(self.mav, key, link_id)

    def send(self, msg) -> None:
        self.sock.sendto(msg.pack(self.mav), self.dest)

    def heartbeat(self, armed: bool, main_mode: int):
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0
        return self.mav.heartbeat_encode(
            mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base, main_mode << 16, 4
        )

    def attitude(self, ms: int, roll: float):
        return self.mav.attitude_encode(ms, roll, 0.0, 0.0, 0.0, 0.0, 0.0)

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def signed_link():
    from companion.autopilot.mavlink_link import SignedAutopilotLink
    from companion.io.clock import RealtimeClock
    from companion.service.config import LinkConfig

    port = free_udp_port()
    made = []

    def make(allow_unsigned: bool = False):
        link = SignedAutopilotLink(
            LinkConfig(url=f"udpin:127.0.0.1:{port}"), RealtimeClock(), key=KEY, link_id=1,
            allow_unsigned=allow_unsigned,
        )  # fmt: skip
        assert link.open()
        made.append(link)
        return link, port

    yield make
    for link in made:
        link.close()


def _pump(link, duration: float = 0.15) -> list:
    samples, end = [], time.monotonic() + duration
    while time.monotonic() < end:
        samples += link.poll()
        time.sleep(0.005)
    return samples


def test_the_companion_refuses_what_is_not_signed_by_the_autopilot(signed_link):
    """Signing on, defaults: an unsigned HEARTBEAT ('disarmed, POSCTL') must not make the
    companion believe the autopilot disarmed while it flies in OFFBOARD, and an ATTITUDE or a
    COMMAND_ACK with a wrong signature must not be used."""
    link, port = signed_link()
    ap = SignedAutopilot(port)
    plain = SignedAutopilot(port, key=None)
    plain.sock.close()
    plain.sock = ap.sock  # the same address: only the signature tells them apart
    forger = SignedAutopilot(port, key=OTHER_KEY)
    forger.sock.close()
    forger.sock = ap.sock
    try:
        ap.send(ap.heartbeat(armed=True, main_mode=6))
        _pump(link)
        assert link.status.connected and link.status.armed and link.status.offboard
        plain.send(plain.heartbeat(armed=False, main_mode=2))
        forger.send(forger.heartbeat(armed=False, main_mode=2))
        forger.send(forger.attitude(10, 1.6))
        plain.send(plain.attitude(20, 1.6))
        arm = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
        plain.send(plain.mav.command_ack_encode(arm, mavlink.MAV_RESULT_ACCEPTED, 0, 0, 0, 0))
        assert _pump(link) == []
        assert link.status.armed and link.status.offboard and link.status.heartbeats == 1
        assert link.last_ack(arm) is None
        assert (link.counters.unsigned, link.counters.bad_signature) == (3, 2)
        ap.send(ap.attitude(30, 0.05))
        assert [s.phi for s in _pump(link)] == pytest.approx([0.05])
    finally:
        ap.close()


def test_a_forged_future_frame_does_not_cut_the_companion_off(signed_link):
    """The autopilot's ids and link id, a wrong key and a timestamp a year ahead: before the
    fix it made every genuine frame of the autopilot 'old', and the link was lost."""
    link, port = signed_link()
    ap = SignedAutopilot(port, link_id=4)
    forger = SignedAutopilot(port, key=OTHER_KEY, link_id=4)
    forger.mav.signing.timestamp = signing_timestamp(time.time() + 3.0e7)
    forger.sock.close()
    forger.sock = ap.sock
    try:
        ap.send(ap.heartbeat(armed=False, main_mode=4))
        _pump(link)
        assert link.status.connected
        forger.send(forger.attitude(10, 1.6))
        ap.send(ap.attitude(20, 0.03))
        ap.send(ap.heartbeat(armed=True, main_mode=6))
        assert [s.phi for s in _pump(link)] == pytest.approx([0.03])
        assert link.status.heartbeats == 2 and link.status.armed
        assert link.counters.bad_signature == 1
    finally:
        ap.close()


def test_allow_unsigned_in_never_admits_what_the_link_acts_on(signed_link):
    link, port = signed_link(allow_unsigned=True)
    ap = SignedAutopilot(port)
    plain = SignedAutopilot(port, key=None)
    plain.sock.close()
    plain.sock = ap.sock
    try:
        ap.send(ap.heartbeat(armed=True, main_mode=6))
        _pump(link)
        received = link.counters.received
        plain.send(plain.heartbeat(armed=False, main_mode=2))
        plain.send(plain.attitude(10, 1.6))
        plain.send(plain.mav.command_ack_encode(400, 0, 0, 0, 0, 0))
        plain.send(plain.mav.extended_sys_state_encode(0, 1))
        plain.send(plain.mav.sys_status_encode(0, 0, 0, 500, 12000, -1, 90, 0, 0, 0, 0, 0, 0))
        assert _pump(link) == [] and link.status.armed
        assert link.counters.unsigned == 4  # SYS_STATUS, which it does not act on, is let in
        assert link.counters.received == received + 1
    finally:
        ap.close()


def test_unsigned_input_is_refused_by_default():
    assert SigningConfig().allow_unsigned_in is False
