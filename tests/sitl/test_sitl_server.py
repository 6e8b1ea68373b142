"""``sitl serve`` as a separate process, talked to with pymavlink over loopback (and a pty)."""

from __future__ import annotations

import os
import socket
import threading
import time
from collections.abc import Iterator

import pytest

from companion.mavlink.env import mavlink as ml
from companion.mavlink.env import mavutil
from lab.bench_server import ServerProcess
from sitl.plant.vehicle import load_vehicle
from sitl.px4.autopilot import AUTOPILOT_VERSION, PX4_SW_VERSION, decode_custom_mode

OFFBOARD = 6 << 16
AUTO_LAND = (4 << 16) | (6 << 24)


def udpin() -> mavutil.mavudp:
    """A pymavlink peer listening on a free loopback port (replies go to the sender)."""
    return mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255, source_component=190)


def port_of(conn: mavutil.mavudp) -> int:
    return conn.port.getsockname()[1]


class Peer:
    """A server process plus a pymavlink connection on its offboard link."""

    def __init__(self, *args: str) -> None:
        self.conn = udpin()
        self.server = ServerProcess(
            ["--offboard-bind", "0", "--gcs-bind", "0",
             "--offboard-target", f"127.0.0.1:{port_of(self.conn)}", *args]
        )  # fmt: skip

    def __enter__(self) -> Peer:
        try:
            self.server.start()
            self.heartbeat()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        try:
            rc = self.server.stop()
            assert rc == 0, f"sitl serve exited with {rc}:\n{self.server.log()}"
        finally:
            self.server.cleanup()
            self.conn.close()

    def heartbeat(self, timeout: float = 5.0):
        hb = self.conn.recv_match(type="HEARTBEAT", blocking=True, timeout=timeout)
        assert hb is not None, self.server.log()
        return hb

    def command(self, cmd: int, *params: float, target: int = 1, timeout: float = 3.0):
        p = [*params, *([0.0] * (7 - len(params)))]
        self.conn.mav.command_long_send(target, 1, cmd, 0, *p)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            m = self.conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.2)
            if m is not None and m.command == cmd:
                return m
        return None

    def wait_for(self, predicate, timeout: float, kind: str | None = None):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            m = self.conn.recv_match(type=kind, blocking=True, timeout=0.2)
            if m is not None and predicate(m):
                return m
        return None

    def actuator(self, c: float | list[float]) -> None:
        """One SET_ACTUATOR_CONTROL_TARGET, group 0: c for every motor, or one per motor."""
        controls = [c] * 4 if isinstance(c, float) else c
        self.conn.mav.set_actuator_control_target_send(0, 0, 1, 1, [*controls, 0, 0, 0, 0][:8])


class Streamer:
    """Streams SET_ACTUATOR_CONTROL_TARGET at 50 Hz from a thread (realtime tests)."""

    def __init__(self, peer: Peer, value: float | list[float] = 0.0) -> None:
        self.peer, self.value = peer, value
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.wait(0.02):
            self.peer.actuator(self.value)

    def __enter__(self) -> Streamer:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(2.0)


@pytest.fixture(scope="module")
def peer() -> Iterator[Peer]:
    with Peer("--clock", "realtime") as p:
        yield p


def test_heartbeat_contents(peer: Peer):
    hb = peer.heartbeat()
    assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1
    assert hb.type == ml.MAV_TYPE_QUADROTOR
    assert hb.autopilot == ml.MAV_AUTOPILOT_PX4
    assert hb.base_mode & ml.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & ml.MAV_MODE_FLAG_SAFETY_ARMED
    assert decode_custom_mode(hb.custom_mode) == (4, 3)  # AUTO.LOITER
    assert hb.system_status == ml.MAV_STATE_STANDBY
    assert hb.get_msgbuf()[0] == 0xFD  # MAVLink 2


def test_every_command_long_is_acknowledged(peer: Peer):
    cases = [
        (ml.MAV_CMD_REQUEST_MESSAGE, (ml.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,), 0),
        (ml.MAV_CMD_REQUEST_MESSAGE, (ml.MAVLINK_MSG_ID_HOME_POSITION,), 0),
        (ml.MAV_CMD_GET_MESSAGE_INTERVAL, (ml.MAVLINK_MSG_ID_ATTITUDE,), 0),
        (ml.MAV_CMD_DO_SET_MODE, (1, 6), ml.MAV_RESULT_TEMPORARILY_REJECTED),  # no stream yet
        (ml.MAV_CMD_COMPONENT_ARM_DISARM, (0,), 0),  # disarm while disarmed
        (ml.MAV_CMD_NAV_LAND, (), ml.MAV_RESULT_TEMPORARILY_REJECTED),  # not armed
        (31000, (), ml.MAV_RESULT_UNSUPPORTED),
        (ml.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, (1,), ml.MAV_RESULT_UNSUPPORTED),
    ]
    for cmd, params, result in cases:
        ack = peer.command(cmd, *params)
        assert ack is not None, f"no COMMAND_ACK for {cmd}"
        assert ack.result == result, (cmd, ack.result)
        assert ack.target_system == 255 and ack.target_component == 190
    # Addressed to another system: PX4 ignores it.
    assert peer.command(ml.MAV_CMD_REQUEST_MESSAGE, 148, target=7, timeout=0.5) is None


def test_autopilot_version_on_request(peer: Peer):
    ack = peer.command(ml.MAV_CMD_REQUEST_MESSAGE, AUTOPILOT_VERSION)
    assert ack is not None and ack.result == ml.MAV_RESULT_ACCEPTED
    v = peer.wait_for(lambda m: True, 2.0, "AUTOPILOT_VERSION")
    assert v is not None and v.flight_sw_version == PX4_SW_VERSION
    assert v.capabilities & ml.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert v.capabilities & ml.MAV_PROTOCOL_CAPABILITY_COMMAND_INT


def attitude_rate(peer: Peer, seconds: float = 1.0) -> float:
    peer.conn.recv_match(type="ATTITUDE", blocking=True, timeout=1.0)
    n, t0 = 0, time.monotonic()
    while time.monotonic() - t0 < seconds:
        if peer.conn.recv_match(type="ATTITUDE", blocking=True, timeout=0.1) is not None:
            n += 1
    return n / seconds


def test_set_message_interval_changes_attitude_rate(peer: Peer):
    assert 60 <= attitude_rate(peer) <= 130  # default 100 Hz on the onboard link
    ack = peer.command(ml.MAV_CMD_SET_MESSAGE_INTERVAL, ml.MAVLINK_MSG_ID_ATTITUDE, 100_000)
    assert ack.result == ml.MAV_RESULT_ACCEPTED
    try:
        assert 5 <= attitude_rate(peer) <= 15
    finally:
        peer.command(ml.MAV_CMD_SET_MESSAGE_INTERVAL, ml.MAVLINK_MSG_ID_ATTITUDE, 0)


def test_garbage_does_not_crash_it(peer: Peer):
    rng = __import__("random").Random(1)
    good = ml.MAVLink_command_long_message(
        1, 1, ml.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0
    )
    frame = bytearray(good.pack(ml.MAVLink(None, 255, 190)))
    bad_crc = bytes(frame[:-1]) + bytes([frame[-1] ^ 0xFF])
    target = ("127.0.0.1", peer.server.ports["offboard"])
    junk = [bytes(rng.randrange(256) for _ in range(rng.randrange(1, 600))) for _ in range(50)]
    junk += [bad_crc, bytes(frame[:7]), bytes(frame[:-3]), b"\xfd" * 300, b"\xfe\x09", b""]
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for j in junk:
            s.sendto(j, target)
            peer.conn.port.sendto(j, target)  # from the peer's own address too
    ack = peer.command(ml.MAV_CMD_REQUEST_MESSAGE, AUTOPILOT_VERSION)
    assert ack is not None and ack.result == ml.MAV_RESULT_ACCEPTED
    assert peer.server.proc.running()


def test_offboard_rules_and_loss_failsafe():
    with Peer("--clock", "realtime", "--offboard-loss", "land") as p:
        ack = p.command(ml.MAV_CMD_DO_SET_MODE, 1, 6)
        assert ack.result in (ml.MAV_RESULT_DENIED, ml.MAV_RESULT_TEMPORARILY_REJECTED)
        hover = [float(c) for c in load_vehicle("quad_x").hover_command()]
        with Streamer(p, value=[c * 1.15 for c in hover]) as streamer:
            time.sleep(0.4)
            ack = p.command(ml.MAV_CMD_DO_SET_MODE, 1, 6)
            assert ack.result == ml.MAV_RESULT_TEMPORARILY_REJECTED  # streamed only 0.4 s
            time.sleep(1.0)
            # Streaming strongly, but not OFFBOARD + armed: the vehicle stays on the ground.
            lpn = p.wait_for(lambda m: True, 1.0, "LOCAL_POSITION_NED")
            assert lpn.z > -0.05
            assert p.command(ml.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == 0
            time.sleep(0.3)
            lpn = p.wait_for(lambda m: True, 1.0, "LOCAL_POSITION_NED")
            assert lpn.z > -0.05  # armed, but not in OFFBOARD: idle
            assert p.command(ml.MAV_CMD_DO_SET_MODE, 1, 6).result == ml.MAV_RESULT_ACCEPTED
            hb = p.wait_for(lambda m: m.custom_mode == OFFBOARD, 2.5, "HEARTBEAT")
            assert hb is not None and hb.base_mode & ml.MAV_MODE_FLAG_SAFETY_ARMED
            assert hb.system_status == ml.MAV_STATE_ACTIVE
            assert p.wait_for(lambda m: m.z < -0.3, 3.0, "LOCAL_POSITION_NED") is not None
            streamer.value = hover
        # Stream stopped: after COM_OF_LOSS_T, AUTO.LAND, CRITICAL, STATUSTEXT, then disarm.
        text = p.wait_for(lambda m: "Failsafe" in m.text, 3.0, "STATUSTEXT")
        assert text is not None and text.severity <= ml.MAV_SEVERITY_CRITICAL
        hb = p.wait_for(lambda m: m.custom_mode == AUTO_LAND, 2.0, "HEARTBEAT")
        assert hb is not None and hb.system_status == ml.MAV_STATE_CRITICAL
        hb = p.wait_for(lambda m: not m.base_mode & ml.MAV_MODE_FLAG_SAFETY_ARMED, 15.0,
                        "HEARTBEAT")  # fmt: skip
        assert hb is not None, "did not land and disarm"
        lpn = p.wait_for(lambda m: True, 1.0, "LOCAL_POSITION_NED")
        assert lpn.z > -0.05


def drain(conn, seconds: float) -> list:
    out, deadline = [], time.monotonic() + seconds
    while time.monotonic() < deadline:
        m = conn.recv_match(blocking=True, timeout=0.01)
        if m is not None:
            out.append(m)
    return out


def test_lockstep_steps_one_period_per_actuator_message_then_free_runs():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as mocap_sock:
        mocap_sock.bind(("127.0.0.1", 0))
        mocap_sock.setblocking(False)
        mocap_port = mocap_sock.getsockname()[1]
        with Peer("--clock", "lockstep", "--mocap-target", f"127.0.0.1:{mocap_port}",
                  "--mocap-message", "vision_position_estimate") as p:  # fmt: skip
            parser = ml.MAVLink(None)
            p.actuator(0.0)
            msgs = drain(p.conn, 0.2)
            t = max(m.time_boot_ms for m in msgs if m.get_type() == "ATTITUDE")
            heartbeats = 0
            for k in range(60):
                p.actuator(0.0)
                burst = []
                while True:
                    m = p.conn.recv_match(blocking=True, timeout=2.0)
                    assert m is not None, f"no reply to actuator message {k}"
                    burst.append(m)
                    if m.get_type() == "ATTITUDE" and m.time_boot_ms == t + 20:
                        break
                    if m.get_type() == "ATTITUDE":
                        assert m.time_boot_ms < t + 20
                heartbeats += sum(m.get_type() == "HEARTBEAT" for m in burst)
                t += 20
                if k % 20 == 0:
                    # The ATTITUDE ends the step: nothing follows; mocap of the step is queued.
                    assert drain(p.conn, 0.05) == []
                    data = mocap_sock.recv(2048)
                    vis = parser.parse_buffer(data)[0]
                    assert vis.get_type() == "VISION_POSITION_ESTIMATE"
                    assert vis.get_srcSystem() == 255 and vis.get_srcComponent() == 197
                    assert vis.usec <= t * 1000
                    while True:  # empty the mocap socket
                        try:
                            mocap_sock.recv(2048)
                        except BlockingIOError:
                            break
            assert 1 <= heartbeats <= 2  # 1 Hz of simulated time over 1.2 s
            # No actuator messages: after --lockstep-timeout it free-runs on the wall clock.
            msgs = drain(p.conn, 1.5)
            times = [m.time_boot_ms for m in msgs if m.get_type() == "ATTITUDE"]
            assert times and 600 <= times[-1] - t <= 1300
            assert any(m.get_type() == "HEARTBEAT" for m in msgs)


def _step(p: Peer, t_end: int) -> list:
    """One lockstep step: an actuator message, then the messages up to the ATTITUDE stamped
    ``t_end``."""
    p.actuator(0.0)
    burst = []
    while True:
        m = p.conn.recv_match(blocking=True, timeout=2.0)
        assert m is not None, "no reply to an actuator message"
        burst.append(m)
        if m.get_type() == "ATTITUDE" and m.time_boot_ms >= t_end:
            return burst


@pytest.mark.parametrize(
    ("free_run_first", "spin"), [(False, "0.001"), (True, "0.001"), (True, "0")]
)
def test_lockstep_steps_on_the_period_grid_two_attitudes_each(free_run_first: bool, spin: str):
    """At 100 Hz a 20 ms step sends exactly two ATTITUDE, the second one ending the step at
    the new time -- also after a free run left the simulated time off the 20 ms grid; the same
    whether the server busy-polls for the next actuator message or sleeps."""
    with Peer("--clock", "lockstep", "--no-gcs", "--lockstep-timeout", "0.3",
              "--lockstep-spin", spin) as p:  # fmt: skip
        if free_run_first:
            time.sleep(0.5)  # free-runs on the wall clock: the time is anywhere on the ms grid
        p.actuator(0.0)  # ends the free run; may complete the free run's period first
        msgs = drain(p.conn, 0.2)  # the free run's messages, then the step's
        t = max(m.time_boot_ms for m in msgs if m.get_type() == "ATTITUDE")
        assert t % 20 == 0
        for k in range(40):
            burst = _step(p, t + 20)
            t += 20
            atts = [m.time_boot_ms for m in burst if m.get_type() == "ATTITUDE"]
            assert atts == [t - 10, t], burst
            assert burst[-1].get_type() == "ATTITUDE"
            if k % 10 == 0:
                assert drain(p.conn, 0.02) == []  # nothing after the step's final ATTITUDE


def test_serial_pty_link():
    conn = udpin()
    server = ServerProcess(["--offboard-bind", "0", "--gcs-bind", "0", "--offboard-target",
                            f"127.0.0.1:{port_of(conn)}", "--serial", "pty",
                            "--serial-path-file", "PLACEHOLDER"])  # fmt: skip
    server.args[server.args.index("PLACEHOLDER")] = str(server.ready_file.with_name("pty"))
    serial_conn = None
    try:
        server.start()
        path = server.ready_file.with_name("pty").read_text().strip()
        assert path == server.serial and os.path.exists(path)
        serial_conn = mavutil.mavlink_connection(path, baud=921600, source_system=255,
                                                 source_component=190)  # fmt: skip
        hb = serial_conn.recv_match(type="HEARTBEAT", blocking=True, timeout=5.0)
        assert hb is not None and hb.autopilot == ml.MAV_AUTOPILOT_PX4
        assert serial_conn.recv_match(type="ATTITUDE", blocking=True, timeout=2.0) is not None
        serial_conn.mav.command_long_send(1, 1, ml.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0,
                                          0, 0)  # fmt: skip
        v = serial_conn.recv_match(type="AUTOPILOT_VERSION", blocking=True, timeout=3.0)
        assert v is not None and v.flight_sw_version == PX4_SW_VERSION
        serial_conn.write(os.urandom(500))  # garbage on the serial line
        # A stream parser may swallow the next frame into a garbage frame's claimed length
        # (PX4's does too): a client retries, as MAVSDK and the companion do.  A garbage header
        # can claim up to 280 bytes (255 + header + signature): 10 tries of 41 bytes get past it.
        for _ in range(10):
            serial_conn.mav.command_long_send(1, 1, 31000, 0, 0, 0, 0, 0, 0, 0, 0)
            ack = serial_conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.5)
            if ack is not None:
                break
        assert ack is not None and ack.result == ml.MAV_RESULT_UNSUPPORTED
    finally:
        if serial_conn is not None:
            serial_conn.close()
        rc = server.stop()
        server.cleanup()
        conn.close()
    assert rc == 0


def test_mocap_datagrams_match_local_position():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as mocap_sock:
        mocap_sock.bind(("127.0.0.1", 0))
        mocap_sock.settimeout(2.0)
        port = mocap_sock.getsockname()[1]
        with Peer("--clock", "realtime", "--mocap-target", f"127.0.0.1:{port}") as p:
            parser = ml.MAVLink(None)
            mocap = []
            t0 = time.monotonic()
            while time.monotonic() - t0 < 0.5:
                data, addr = mocap_sock.recvfrom(2048)
                assert addr[0] == "127.0.0.1"
                mocap += parser.parse_buffer(data) or []
            assert 25 <= len(mocap) <= 80  # 100 Hz
            m = mocap[-1]
            assert m.get_type() == "ATT_POS_MOCAP"
            assert (m.get_srcSystem(), m.get_srcComponent()) == (255, 197)
            assert m.q[0] == pytest.approx(1.0, abs=1e-3)  # level on the ground
            lpn = p.wait_for(lambda _: True, 2.0, "LOCAL_POSITION_NED")
            assert (m.x, m.y, m.z) == pytest.approx((lpn.x, lpn.y, lpn.z), abs=0.01)


# -- the server's sockets, in-process ------------------------------------------------------------
def _udp_link(bind_port: int = 0, target_port: int = 9):
    from sitl.server import UdpLink

    return UdpLink("offboard", ("127.0.0.1", bind_port), ("127.0.0.1", target_port), "onboard",
                   1, 1, True)  # fmt: skip


def _sender(key: bytes | None = None) -> tuple[socket.socket, ml.MAVLink]:
    from companion.mavlink.signing import apply_signing

    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    mav = ml.MAVLink(None, 1, 191)
    if key is not None:
        apply_signing(mav, key, 2)
    return sock, mav


def _read_when_in(link, timeout: float = 2.0) -> list:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        msgs = link.read()
        if msgs or link.stats.rx_bad:
            return msgs
        time.sleep(0.005)
    return []


def test_a_bind_port_in_use_is_a_clear_error_naming_the_flag():
    from companion.core.errors import ConfigError

    first = _udp_link()
    try:
        with pytest.raises(ConfigError, match=rf"--offboard-bind: UDP port 127.0.0.1:{first.port}"):
            _udp_link(first.port)
    finally:
        first.close()


def test_with_signing_only_a_signed_datagram_moves_the_reply_target():
    """Without signing the link replies to the newest valid sender, as PX4 does; with signing
    an unsigned (or wrongly signed) HEARTBEAT from a stranger must not divert the stream."""
    from companion.mavlink.signing import autopilot_policy

    key = bytes(range(1, 33))
    plain_link, signed_link = _udp_link(), _udp_link()
    autopilot_policy(signed_link.mav, key)
    stranger, plain = _sender()
    forger, forged = _sender(bytes(range(100, 132)))
    peer, signer = _sender(key)
    try:
        hb = plain.heartbeat_encode(6, 8, 0, 0, 0)
        stranger.sendto(hb.pack(plain), ("127.0.0.1", plain_link.port))
        assert _read_when_in(plain_link)
        assert plain_link.target == stranger.getsockname()
        for sock, mav in ((stranger, plain), (forger, forged)):
            sock.sendto(mav.heartbeat_encode(6, 8, 0, 0, 0).pack(mav),
                        ("127.0.0.1", signed_link.port))  # fmt: skip
            _read_when_in(signed_link)
            assert signed_link.target == ("127.0.0.1", 9)
        peer.sendto(signer.heartbeat_encode(6, 8, 0, 0, 0).pack(signer),
                    ("127.0.0.1", signed_link.port))  # fmt: skip
        assert _read_when_in(signed_link)
        assert signed_link.target == peer.getsockname()
    finally:
        for s in (stranger, forger, peer):
            s.close()
        plain_link.close()
        signed_link.close()
