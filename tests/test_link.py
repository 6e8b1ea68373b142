"""The MAVLink link: ATTITUDE conversion, bad input, heartbeat loss / reconnect, tlog, serial."""

from __future__ import annotations

import itertools
import math
import os
import socket
import time

import pytest

from companion import rx_stamps
from companion.clock import LockstepClock, RealtimeClock
from companion.link import AutopilotLink, attitude_sample
from companion.log_files import LogDirectory, RotatingTlog
from companion.mavlink_env import mavlink, mavutil
from companion.rx_stamps import BootClockArrivals
from companion.service_config import LinkConfig
from tests.e2e_helpers import encoder, free_udp_port, pack, wait_for


def test_attitude_sample_converts_frd_ned_to_controller_frames():
    s = attitude_sample(7.0, (1234, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6))
    assert s.t == 7.0
    assert (s.phi, s.theta, s.psi) == pytest.approx((0.1, -0.2, -0.3))
    assert (s.p, s.q, s.r) == pytest.approx((0.4, -0.5, -0.6))


class Peer:
    """The autopilot side of a UDP link under test: sends from its own socket."""

    def __init__(self, port: int, system: int = 1, component: int = 1) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.5)
        self.dest = ("127.0.0.1", port)
        self.mav = encoder(system, component)
        self.parser = encoder(0, 0)

    def send(self, msg) -> None:
        self.sock.sendto(pack(self.mav, msg), self.dest)

    def raw(self, data: bytes) -> None:
        self.sock.sendto(data, self.dest)

    def heartbeat(self, armed: bool = False, mode: int = 4 << 16):
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0
        return self.mav.heartbeat_encode(
            mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base, mode, 3
        )

    def received(self, duration: float = 0.3) -> list:
        out, end = [], time.monotonic() + duration
        while time.monotonic() < end:
            try:
                data, _ = self.sock.recvfrom(65536)
            except TimeoutError:
                break
            out += [m for m in self.parser.parse_buffer(data) or [] if m.get_type() != "BAD_DATA"]
        return out

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def udp_link(tmp_path):
    port = free_udp_port()
    cfg = LinkConfig(url=f"udpin:127.0.0.1:{port}", heartbeat_timeout=1.05)
    link = AutopilotLink(cfg, RealtimeClock(), RotatingTlog(LogDirectory(tmp_path), "t"))
    assert link.open()
    peer = Peer(port)
    try:
        yield link, peer
    finally:
        link.close()
        peer.close()


def pump(link: AutopilotLink, duration: float = 0.1) -> list:
    samples, end = [], time.monotonic() + duration
    while time.monotonic() < end:
        samples += link.poll()
        link.housekeeping()
        time.sleep(0.005)
    return samples


def test_heartbeat_connects_and_requests_streams(udp_link):
    link, peer = udp_link
    peer.send(peer.heartbeat())
    pump(link)
    assert link.status.connected and link.drain_events()[0].kind == "connected"
    cmds = [m for m in peer.received() if m.get_type() == "COMMAND_LONG"]
    intervals = {
        int(m.param1): m.param2 for m in cmds if m.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
    }
    assert intervals[mavlink.MAVLINK_MSG_ID_ATTITUDE] == pytest.approx(10000.0)
    assert intervals[mavlink.MAVLINK_MSG_ID_HIGHRES_IMU] == -1.0  # unused stream switched off
    assert all(m.get_srcSystem() == 1 and m.get_srcComponent() == 191 for m in cmds)


def test_attitude_received_and_stamped_on_the_service_clock(udp_link):
    link, peer = udp_link
    peer.send(peer.mav.attitude_encode(5000, 0.1, 0.0, 0.0, 0.0, 0.0, 0.0))
    samples = pump(link)
    assert len(samples) == 1 and samples[0].phi == pytest.approx(0.1)
    assert 0.0 <= link.clock.now() - samples[0].t < 0.2  # arrival time, not time_boot_ms


def test_bad_input_is_counted_and_never_raises(udp_link):
    link, peer = udp_link
    good = pack(peer.mav, peer.heartbeat())
    peer.raw(os.urandom(300))
    peer.raw(good[:7])  # truncated
    corrupt = bytearray(good)
    corrupt[-1] ^= 0xFF  # CRC
    peer.raw(bytes(corrupt))
    peer.raw(b"\xfd" + os.urandom(40))
    Peer(peer.dest[1], system=42).send(peer.heartbeat())  # another system
    Peer(peer.dest[1], component=99).send(peer.heartbeat())  # another component
    peer.send(peer.mav.attitude_encode(1, math.nan, 0.0, 0.0, 0.0, 0.0, 0.0))
    peer.send(peer.mav.attitude_encode(2, 0.0, 0.0, 0.0, 0.0, 0.0, -math.inf))  # a rate
    peer.send(peer.heartbeat())
    pump(link, 0.2)
    c = link.counters
    assert c.bad_data + c.unknown_id >= 2 and c.truncated >= 1
    assert c.other_system == 1 and c.other_component == 1 and c.bad_attitude == 2
    assert link.status.connected and link.status.heartbeats == 1


def test_heartbeat_loss_then_reconnect_requests_streams_again(udp_link):
    link, peer = udp_link
    peer.send(peer.heartbeat())
    pump(link, 0.05)
    peer.received()
    link.drain_events()
    pump(link, 1.2)  # silence > heartbeat_timeout
    assert not link.status.connected and link.counters.heartbeat_losses == 1
    assert [e.kind for e in link.drain_events()] == ["lost"]
    peer.send(peer.heartbeat())
    pump(link, 0.05)
    assert link.status.connected and link.counters.reconnects == 1
    cmds = [m for m in peer.received() if m.get_type() == "COMMAND_LONG"]
    assert any(m.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL for m in cmds)


def test_acks_update_arming_and_mode(udp_link):
    link, peer = udp_link
    peer.send(peer.heartbeat())
    pump(link, 0.05)
    link.set_offboard()
    link.arm(True)
    cmds = [m for m in peer.received() if m.get_type() == "COMMAND_LONG"]
    mode = next(m for m in cmds if m.command == mavlink.MAV_CMD_DO_SET_MODE)
    assert (mode.param1, mode.param2) == (1.0, 6.0)
    for cmd in (mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_CMD_COMPONENT_ARM_DISARM):
        peer.send(peer.mav.command_ack_encode(cmd, mavlink.MAV_RESULT_ACCEPTED, 0, 0, 0, 0))
    pump(link, 0.05)
    assert link.status.armed and link.status.offboard
    assert link.last_ack(mavlink.MAV_CMD_COMPONENT_ARM_DISARM)[0] == mavlink.MAV_RESULT_ACCEPTED


def test_actuator_targets_group0_controls(udp_link):
    link, peer = udp_link
    peer.send(peer.heartbeat())
    pump(link, 0.05)
    peer.received()
    link.send_actuators(1.5, (0.1, 0.2, 0.3, 0.4))
    msg = next(m for m in peer.received() if m.get_type() == "SET_ACTUATOR_CONTROL_TARGET")
    assert msg.group_mlx == 0 and msg.time_usec == 1_500_000
    assert list(msg.controls) == pytest.approx([0.1, 0.2, 0.3, 0.4, 0, 0, 0, 0])
    assert (msg.target_system, msg.target_component) == (1, 1)


def test_tlog_has_both_directions_and_pymavlink_reads_it(udp_link):
    link, peer = udp_link
    peer.send(peer.heartbeat())
    peer.send(peer.mav.attitude_encode(20, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    pump(link, 0.05)
    link.send_actuators(0.02, (0.0,) * 4)
    path = link._tlog.path
    link.close()
    log = mavutil.mavlink_connection(str(path))
    seen = set()
    while (m := log.recv_match()) is not None:
        seen.add((m.get_srcComponent(), m.get_type()))
    assert {(1, "HEARTBEAT"), (1, "ATTITUDE")} <= seen
    assert {(191, "SET_ACTUATOR_CONTROL_TARGET"), (191, "COMMAND_LONG")} <= seen


def test_lockstep_clock_follows_attitude_time(tmp_path):
    port = free_udp_port()
    clock = LockstepClock()
    link = AutopilotLink(LinkConfig(url=f"udpin:127.0.0.1:{port}"), clock, None)
    link.open()
    peer = Peer(port)
    try:
        peer.send(peer.mav.attitude_encode(2340, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
        samples = pump(link, 0.05)
        assert clock.now() == pytest.approx(2.34) and samples[0].t == pytest.approx(2.34)
    finally:
        link.close()
        peer.close()


def test_serial_link_through_a_pty():
    master, slave = os.openpty()
    link = AutopilotLink(LinkConfig(url=os.ttyname(slave)), RealtimeClock(), None)
    try:
        assert link.open()
        mav = encoder(1, 1)
        hb = mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0, 3)
        os.write(master, os.urandom(50))
        # garbage can open a bogus frame that swallows what follows (as on any serial MAVLink
        # link), so the autopilot's heartbeat repeats, as a real one does at 1 Hz

        def heartbeat_then_connected() -> bool:
            os.write(master, pack(mav, hb))
            link.poll()
            return link.status.connected

        assert wait_for(heartbeat_then_connected, 2.0)
        assert link.counters.bad_data >= 1
        data = os.read(master, 4096)  # the stream requests went out on the serial line
        msgs = encoder(0, 0).parse_buffer(data) or []
        assert any(m.get_type() == "COMMAND_LONG" for m in msgs)
    finally:
        link.close()
        os.close(master)
        os.close(slave)


def _stream_read_late(
    arrivals: BootClockArrivals,
    seconds: float,
    delay: float,
    rate_error: float = 0.0,
    boot0: float = 0.0,
    t0: float = 0.0,
):
    """A 100 Hz stream with transport ``delay`` read at 50 Hz deadlines (off the stream's phase)
    on the service clock; the autopilot clock runs ``rate_error`` fast.  Yields (estimated
    arrival, true arrival, read time)."""
    reads = [t0 + 0.0137 + 0.02 * k for k in range(int(seconds * 50))]
    msgs = [t0 + 0.01 * i for i in range(int(seconds * 100))]
    j = 0
    for read in reads:
        while j < len(msgs) and msgs[j] + delay <= read:
            boot = boot0 + (msgs[j] - t0) * (1.0 + rate_error)
            yield arrivals.arrival(round(boot, 3), read), msgs[j] + delay, read
            j += 1


def test_boot_clock_arrivals_recover_the_arrival_time_of_a_late_read():
    got = list(_stream_read_late(BootClockArrivals(), 30.0, delay=0.003))
    est, true, read = got[0]
    assert est == read  # nothing learned yet: the time of the read
    assert all(e <= r for e, _, r in got)  # never after the read
    waited = [r - t for _, t, r in got]
    assert max(waited) > 0.01  # the reads were late, by up to a stream period
    assert max(abs(e - t) for e, t, _ in got[100:]) < 1.5e-3  # time_boot_ms: whole ms
    steps = [b[0] - a[0] for a, b in itertools.pairwise(got[100:])]
    assert steps == pytest.approx([0.01] * len(steps), abs=1e-9)  # the autopilot's intervals


def test_boot_clock_arrivals_follow_clock_drift_and_restart_after_a_reboot():
    arrivals = BootClockArrivals()
    drift = list(_stream_read_late(arrivals, 120.0, delay=0.002, rate_error=-100e-6))
    assert max(abs(e - t) for e, t, _ in drift[500:]) < 2e-3  # 100 ppm over two minutes
    # the autopilot reboots: its boot clock restarts at 0 while the service clock goes on;
    # this stream's phase is locked to the reads so that no message waits < 9.7 ms
    after = list(_stream_read_late(arrivals, 10.0, delay=0.004, boot0=0.0, t0=130.0))
    assert after[0][0] == after[0][2]  # the estimate started over
    assert min(r - t for _, t, r in after) > 0.0096
    assert all(0.0 <= e - t <= 0.0098 for e, t, _ in after)  # late by < one stream period
    steps = [b[0] - a[0] for a, b in itertools.pairwise(after[1:])]
    assert steps == pytest.approx([0.01] * len(steps), abs=1e-9)


def test_serial_link_is_read_late_and_timed_by_the_autopilot_clock():
    """Realtime serial: read once per cycle like UDP, an ATTITUDE read 0.1 s late keeps the
    time it arrived, from its time_boot_ms (a serial port has no kernel receive stamps)."""
    master, slave = os.openpty()
    link = AutopilotLink(LinkConfig(url=os.ttyname(slave)), RealtimeClock(), None)
    try:
        assert link.open() and link.reads_late
        mav = encoder(1, 1)
        os.write(master, pack(mav, mav.attitude_encode(1000, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)))
        assert wait_for(lambda: len(link.poll()) == 1, 1.0)  # read at once: learns the offset
        time.sleep(0.1)
        os.write(master, pack(mav, mav.attitude_encode(1100, 0.2, 0.0, 0.0, 0.0, 0.0, 0.0)))
        time.sleep(0.1)
        before_read = link.clock.now()
        samples = link.poll()
        assert len(samples) == 1 and samples[0].phi == pytest.approx(0.2)
        assert before_read - 0.13 < samples[0].t <= before_read - 0.08
        assert time.perf_counter_ns() - link.last_attitude_ns >= 80_000_000
    finally:
        link.close()
        os.close(master)
        os.close(slave)
    master, slave = os.openpty()
    lockstep = AutopilotLink(LinkConfig(url=os.ttyname(slave)), LockstepClock(), None)
    try:
        assert lockstep.open() and not lockstep.reads_late  # lockstep reads on arrival
    finally:
        lockstep.close()
        os.close(master)
        os.close(slave)


def test_serial_port_that_goes_away_is_closed_and_reopened_later():
    """The serial port is read straight from its descriptor: a device that goes away (here the
    pty's other end closes) is an I/O error, the port is closed and retried, nothing raises."""
    master, slave = os.openpty()
    link = AutopilotLink(LinkConfig(url=os.ttyname(slave), reconnect_interval=0.2),
                         RealtimeClock(), None)  # fmt: skip
    try:
        assert link.open()
        os.close(master)
        assert link.poll() == []
        assert not link.is_open and link.counters.io_errors == 1
    finally:
        link.close()
        os.close(slave)


def test_realtime_udp_link_read_late_keeps_the_kernel_arrival_time(udp_link):
    """The realtime service reads the link once per cycle: a message read late is stamped when
    it arrived (kernel receive stamp), not when it was read."""
    link, peer = udp_link
    assert link.reads_late
    time.sleep(0.05)  # the kernel turns receive stamping on shortly after the first request
    peer.send(peer.heartbeat())
    peer.send(peer.mav.attitude_encode(5000, 0.1, 0.0, 0.0, 0.0, 0.0, 0.0))
    time.sleep(0.1)
    before_read = link.clock.now()
    samples = link.poll()
    assert len(samples) == 1 and samples[0].phi == pytest.approx(0.1)
    assert samples[0].t <= before_read - 0.1 + 0.005  # arrived before the sleep
    assert link.status.last_heartbeat_t <= before_read - 0.1 + 0.005
    assert time.perf_counter_ns() - link.last_attitude_ns >= 95_000_000
    assert link.status.connected


def test_read_late_link_reads_each_waiting_datagram_once_and_no_more(udp_link, monkeypatch):
    """The drain asks poll(2) before each read: one read per datagram waiting, none when the
    socket is empty (no read that fails with EAGAIN, whose exception is the costlier part)."""
    link, peer = udp_link
    reads = []
    real = rx_stamps.recv_stamped
    monkeypatch.setattr(rx_stamps, "recv_stamped", lambda *a: reads.append(1) or real(*a))
    for i in range(3):
        peer.send(peer.mav.attitude_encode(5000 + 10 * i, 0.1 * i, 0.0, 0.0, 0.0, 0.0, 0.0))
    wait_for(lambda: link._waiting(0), 2.0)
    time.sleep(0.05)  # all three are in
    samples = link.poll()
    assert [s.phi for s in samples] == pytest.approx([0.0, 0.1, 0.2]) and len(reads) == 3
    assert link.poll() == [] and len(reads) == 3


def test_lockstep_heartbeat_ahead_of_the_first_attitude_after_a_gap_keeps_the_link():
    """Lockstep: the clock is the autopilot's ATTITUDE time, so a HEARTBEAT read before the
    first ATTITUDE after a gap (the autopilot ran on while the link was silent) is stamped with
    that ATTITUDE's time, not the time before the gap; the sim-time timeout still holds."""
    port = free_udp_port()
    clock = LockstepClock()
    link = AutopilotLink(LinkConfig(url=f"udpin:127.0.0.1:{port}", heartbeat_timeout=1.2), clock)
    link.open()
    peer = Peer(port)
    try:
        peer.send(peer.heartbeat())
        peer.send(peer.mav.attitude_encode(5000, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
        pump(link, 0.05)
        assert link.status.connected
        peer.send(peer.heartbeat())  # 2 s of autopilot time later, then its ATTITUDE
        peer.send(peer.mav.attitude_encode(7000, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
        pump(link, 0.05)
        assert link.status.connected and link.counters.heartbeat_losses == 0
        assert link.status.last_heartbeat_t == pytest.approx(7.0)
        peer.send(peer.mav.attitude_encode(8000, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
        pump(link, 0.05)
        assert link.status.connected
        peer.send(peer.mav.attitude_encode(8300, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
        pump(link, 0.05)  # 1.3 s of autopilot time without a HEARTBEAT
        assert not link.status.connected and link.counters.heartbeat_losses == 1
    finally:
        link.close()
        peer.close()


def test_lockstep_link_is_read_on_arrival(tmp_path):
    port = free_udp_port()
    link = AutopilotLink(LinkConfig(url=f"udpin:127.0.0.1:{port}"), LockstepClock())
    try:
        assert link.open() and not link.reads_late
    finally:
        link.close()
