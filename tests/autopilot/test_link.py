"""The MAVLink link: ATTITUDE conversion, bad input, heartbeat loss / reconnect, tlog, serial."""

from __future__ import annotations

import contextlib
import itertools
import math
import os
import random
import socket
import struct
import threading
import time
import tty
from dataclasses import dataclass, replace

import pytest

from companion.autopilot.interface import ParamRequest
from companion.autopilot.mavlink_link import AutopilotLink, attitude_sample
from companion.autopilot.mavlink_receive import param_value
from companion.io.clock import LockstepClock, RealtimeClock
from companion.io.rx_stamps import BootClockArrivals
from companion.logs.log_files import LogDirectory, RotatingTlog
from companion.mavlink.env import mavlink, mavutil
from companion.service.config import LinkConfig
from tests.e2e_helpers import (
    FakeAutopilot,
    encoder,
    free_udp_port,
    free_udp_ports,
    pack,
    wait_for,
)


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


def connect(link: AutopilotLink, peer: Peer) -> None:
    """The peer's HEARTBEAT locks the link to it and connects."""
    peer.send(peer.heartbeat())
    assert wait_for(lambda: bool(link.poll() is not None and link.status.connected), 2.0)
    assert link.peer == peer.sock.getsockname()


def test_a_burst_of_attitudes_keeps_its_order_when_arrival_stamps_tie_or_cross(udp_link):
    """Kernel stamps (wall clock) against the service clock (monotonic) can tie or cross by
    microseconds in a burst; a newer ATTITUDE is then stamped just after the one before it,
    so the core does not refuse it as out of order."""
    link, _ = udp_link
    arrivals = iter([5.000010, 5.000004, 5.000004, 5.000001])  # crossing, tying, a repeat
    link._arrival = lambda: next(arrivals)
    link._rx_age_ns = 1_000
    out: list = []
    for ms in (100, 104, 108, 108):
        link._attitude((ms, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0), out)
    times = [s.t for s in out]
    assert times[0] == 5.000010 and times[0] < times[1] < times[2] < 5.000013
    assert times[3] == 5.000001  # the autopilot's own repeat is left for the core to refuse


def test_battery_status_is_read_and_the_worst_battery_counts(udp_link):
    link, peer = udp_link
    connect(link, peer)
    cells = [3900, 3900, 3900, 3900] + [0xFFFF] * 6

    def battery(i: int, remaining: int, state: int, volts=cells):
        return peer.mav.battery_status_encode(i, 0, 1, 2500, volts, 500, -1, -1, remaining, 0,
                                              state)  # fmt: skip

    def seen(test) -> bool:
        return wait_for(lambda: link.poll() is not None and test(link.status.battery), 2.0)

    peer.send(battery(0, 62, mavlink.MAV_BATTERY_CHARGE_STATE_OK))
    assert seen(lambda b: b is not None)
    b = link.status.battery
    assert (b.level, b.remaining, b.voltage) == ("ok", pytest.approx(0.62), pytest.approx(15.6))
    peer.send(battery(1, 6, mavlink.MAV_BATTERY_CHARGE_STATE_CRITICAL))
    assert seen(lambda b: b.level == "critical")
    peer.send(battery(0, 50, mavlink.MAV_BATTERY_CHARGE_STATE_OK))  # the other, fine, after it
    peer.send(battery(2, -1, mavlink.MAV_BATTERY_CHARGE_STATE_OK, [0xFFFF] * 10))  # not there
    peer.send(battery(1, 5, mavlink.MAV_BATTERY_CHARGE_STATE_CRITICAL))
    assert seen(lambda b: b.remaining == pytest.approx(0.05))
    b = link.status.battery  # the worst battery's level with its own figures
    assert (b.level, b.figures) == ("critical", "5 %, 15.60 V")
    requested = [m for m in peer.received() if m.get_type() == "COMMAND_LONG"
                 and m.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL]  # fmt: skip
    assert any(int(m.param1) == mavlink.MAVLINK_MSG_ID_BATTERY_STATUS for m in requested)


@pytest.mark.parametrize("message", ["actuator_output_status", "servo_output_raw"])
def test_watched_motor_outputs_are_requested_and_collected(udp_link, message):
    """Shadow mode: the watched message is requested at its rate after the connect, and its
    PWM values come out of take_outputs stamped on arrival; the other one is ignored."""
    link, peer = udp_link
    link.watch_outputs(message, 50.0)
    connect(link, peer)
    cmds = [m for m in peer.received() if m.get_type() == "COMMAND_LONG"]
    wanted = getattr(mavlink, f"MAVLINK_MSG_ID_{message.upper()}")
    assert any(int(m.param1) == wanted and m.param2 == pytest.approx(20000.0) for m in cmds)
    pwm = [1100, 1200, 1300, 1400]
    peer.send(peer.mav.actuator_output_status_encode(5, 4, [float(x) for x in pwm] + [0.0] * 28))
    peer.send(peer.mav.servo_output_raw_encode(5, 0, *pwm, 0, 0, 0, 0))
    pump(link)
    (out,) = link.take_outputs()
    assert out.pwm == tuple(float(x) for x in pwm)
    assert 0.0 <= link.clock.now() - out.t < 0.2
    assert link.take_outputs() == []


def test_motor_outputs_are_not_kept_unless_watched(udp_link):
    link, peer = udp_link
    connect(link, peer)
    peer.send(peer.mav.servo_output_raw_encode(5, 0, 1100, 1200, 1300, 1400, 0, 0, 0, 0))
    pump(link)
    assert link.take_outputs() == []


def test_attitude_received_and_stamped_on_the_service_clock(udp_link):
    link, peer = udp_link
    connect(link, peer)
    peer.send(peer.mav.attitude_encode(5000, 0.1, 0.0, 0.0, 0.0, 0.0, 0.0))
    samples = pump(link)
    assert len(samples) == 1 and samples[0].phi == pytest.approx(0.1)
    assert 0.0 <= link.clock.now() - samples[0].t < 0.2  # arrival time, not time_boot_ms


def test_bad_input_is_counted_and_never_raises(udp_link):
    link, peer = udp_link
    connect(link, peer)
    good = pack(peer.mav, peer.heartbeat())
    peer.raw(os.urandom(300))
    peer.raw(good[:7])  # truncated
    corrupt = bytearray(good)
    corrupt[-1] ^= 0xFF  # CRC
    peer.raw(bytes(corrupt))
    peer.raw(b"\xfd" + os.urandom(40))
    for system, component in ((42, 1), (1, 99)):  # another system, another component
        peer.raw(pack(encoder(system, component), peer.heartbeat()))
    not_px4 = encoder(1, 1)
    peer.raw(pack(not_px4, not_px4.heartbeat_encode(2, mavlink.MAV_AUTOPILOT_GENERIC, 0, 0, 3)))
    peer.send(peer.mav.attitude_encode(1, math.nan, 0.0, 0.0, 0.0, 0.0, 0.0))
    peer.send(peer.mav.attitude_encode(2, 0.0, 0.0, 0.0, 0.0, 0.0, -math.inf))  # a rate
    stranger = Peer(peer.dest[1])
    stranger.send(stranger.heartbeat())  # the right ids from another address
    peer.send(peer.heartbeat())
    pump(link, 0.2)
    c = link.counters
    assert c.bad_data >= 2 and c.bad_crc >= 1 and c.truncated >= 1
    assert c.other_system == 1 and c.other_component == 1 and c.bad_attitude == 2
    assert c.not_autopilot == 1 and c.foreign == 1
    assert link.status.connected and link.status.heartbeats == 2
    assert stranger.received(0.1) == []  # nothing was sent to the stranger
    stranger.close()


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
    assert link.last_ack(mavlink.MAV_CMD_COMPONENT_ARM_DISARM).result == mavlink.MAV_RESULT_ACCEPTED


def test_an_ack_for_another_sender_changes_nothing_and_is_counted(udp_link):
    """A ground station's arm, answered by the autopilot on the same link, is not ours."""
    link, peer = udp_link
    peer.send(peer.heartbeat())
    pump(link, 0.05)
    link.arm(True)
    own = (link.cfg.system_id, link.cfg.component_id)
    arm, accepted = mavlink.MAV_CMD_COMPONENT_ARM_DISARM, mavlink.MAV_RESULT_ACCEPTED
    for target in ((255, 190), (own[0], 190), (42, own[1])):
        peer.send(peer.mav.command_ack_encode(arm, accepted, 0, 0, *target))
    pump(link, 0.05)
    assert not link.status.armed and link.counters.foreign_acks == 3
    assert link.last_ack(mavlink.MAV_CMD_COMPONENT_ARM_DISARM) is None
    assert link.counters.rejected()["foreign_acks"] == 3
    peer.send(peer.mav.command_ack_encode(arm, accepted, 0, 0, *own))
    pump(link, 0.05)
    assert link.status.armed


def test_a_refused_arm_or_mode_is_a_refused_event_in_words(udp_link):
    link, peer = udp_link
    peer.send(peer.heartbeat())
    pump(link, 0.05)
    link.set_offboard()
    link.arm(True)
    link.drain_events()
    peer.send(
        peer.mav.command_ack_encode(
            mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_RESULT_TEMPORARILY_REJECTED, 0, 0, 0, 0
        )
    )
    peer.send(peer.mav.command_ack_encode(mavlink.MAV_CMD_COMPONENT_ARM_DISARM,
                                          mavlink.MAV_RESULT_DENIED, 0, 0, 0, 0))  # fmt: skip
    pump(link, 0.05)
    refused = [(e.detail, e.value) for e in link.drain_events() if e.kind == "refused"]
    assert refused == [
        ("the OFFBOARD mode request refused by the autopilot: TEMPORARILY_REJECTED (result 1)",
         mavlink.MAV_CMD_DO_SET_MODE),
        ("arming refused by the autopilot: DENIED (result 2)",
         mavlink.MAV_CMD_COMPONENT_ARM_DISARM),
    ]  # fmt: skip
    assert not link.status.armed and not link.status.offboard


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
        connect(link, peer)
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


class CountingSocket:
    """A socket proxy counting ``recvmsg`` calls (a socket's methods cannot be patched)."""

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self.reads = 0

    def recvmsg(self, *args):
        self.reads += 1
        return self.sock.recvmsg(*args)


def test_read_late_link_reads_each_waiting_datagram_once_and_no_more(udp_link):
    """The drain asks poll(2) before each read: one read per datagram waiting, none when the
    socket is empty (no read that fails with EAGAIN, whose exception is the costlier part)."""
    link, peer = udp_link
    connect(link, peer)
    counting = link._conn.sock = CountingSocket(link._conn.sock)
    for i in range(3):
        peer.send(peer.mav.attitude_encode(5000 + 10 * i, 0.1 * i, 0.0, 0.0, 0.0, 0.0, 0.0))
    wait_for(lambda: link._waiting(0), 2.0)
    time.sleep(0.05)  # all three are in
    samples = link.poll()
    assert [s.phi for s in samples] == pytest.approx([0.0, 0.1, 0.2]) and counting.reads == 3
    assert link.poll() == [] and counting.reads == 3


def test_lockstep_heartbeat_ahead_of_the_first_attitude_after_a_gap_keeps_the_link():
    """Lockstep: the clock is the autopilot's ATTITUDE time, so a HEARTBEAT read before the
    first ATTITUDE after a gap (the autopilot ran on while the link was silent) is stamped with
    that ATTITUDE's time, not the time before the gap; the sim-time timeouts still hold: the
    ATTITUDE keeps the link alive, but not without a HEARTBEAT for ever."""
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
        pump(link, 0.05)  # 1.3 s of autopilot time without a HEARTBEAT: ATTITUDE keeps it
        assert link.status.connected
        for ms in range(8500, 11700, 100):  # 4.7 s without a HEARTBEAT (limit 4 x 1.2 s)
            peer.send(peer.mav.attitude_encode(ms, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
        pump(link, 0.05)
        assert link.status.connected
        peer.send(peer.mav.attitude_encode(11900, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
        pump(link, 0.05)  # 4.9 s
        assert not link.status.connected and link.counters.heartbeat_losses == 1
        assert "no autopilot heartbeat" in link.drain_events()[-1].detail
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


# -- the peer lock, exclusive ports, the read budget ----------------------------------------------
def strangers(port: int, n: int) -> list[Peer]:
    """``n`` senders on other ports, with the autopilot's own ids."""
    return [Peer(port) for _ in range(n)]


def test_peer_lock_drops_strangers_and_never_answers_them(udp_link):
    """Once the autopilot's HEARTBEAT locked the link, datagrams from any other address are
    dropped unread and counted -- junk, empty datagrams, and ATTITUDE / HEARTBEAT with the
    autopilot's ids alike -- and nothing the link sends goes to them (pymavlink's udpin
    connection sent a copy of everything to every address it had heard)."""
    link, peer = udp_link
    crowd = strangers(peer.dest[1], 20)
    try:
        for s in crowd:  # before the lock: nothing of theirs is used, nothing goes to them
            s.raw(b"")
            s.send(s.mav.attitude_encode(100, 1.6, 0.0, 0.0, 0.0, 0.0, 0.0))
        assert pump(link, 0.2) == [] and not link.status.connected
        assert link.counters.unlocked == 20
        connect(link, peer)
        for s in crowd:
            s.raw(b"")
            s.raw(os.urandom(200))
            s.send(s.mav.attitude_encode(200, 1.6, 0.0, 0.0, 0.0, 0.0, 0.0))  # spoofed, 91 deg
            s.send(s.heartbeat(armed=False))
        peer.send(peer.mav.attitude_encode(300, 0.01, 0.0, 0.0, 0.0, 0.0, 0.0))
        samples: list = []
        assert wait_for(lambda: samples.extend(link.poll()) or link.counters.foreign == 80, 2.0)
        samples += pump(link, 0.1)
        link.send_actuators(0.3, (0.5,) * 4)
        link.command_long(mavlink.MAV_CMD_REQUEST_MESSAGE, 148, retries=0)
        for _ in range(4):  # a HEARTBEAT of ours goes out too (1 Hz)
            peer.send(peer.heartbeat())
            pump(link, 0.3)
        assert [s.phi for s in samples] == pytest.approx([0.01])  # the peer's alone
        assert link.status.heartbeats == 5 and link.peer == peer.sock.getsockname()
        assert all(s.received(0.05) == [] for s in crowd)
        got = {m.get_type() for m in peer.received(0.2)}
        assert {"SET_ACTUATOR_CONTROL_TARGET", "COMMAND_LONG", "HEARTBEAT"} <= got
    finally:
        for s in crowd:
            s.close()


def test_the_lock_moves_to_a_new_address_only_after_the_link_was_lost(tmp_path):
    """An autopilot that comes back on another port (a reboot): while the link is up its
    HEARTBEATs from the new address are strangers'; once the link is declared lost (no frame
    from the locked address for link.heartbeat_timeout) the next HEARTBEAT locks it again,
    from the new address, and the streams are requested there."""
    port = free_udp_port()
    link = AutopilotLink(LinkConfig(url=f"udpin:127.0.0.1:{port}", heartbeat_timeout=1.05),
                         RealtimeClock())  # fmt: skip
    old, new = Peer(port), Peer(port)
    try:
        assert link.open()
        connect(link, old)
        link.drain_events()
        old.received(0.1)

        def beat_new_until(done, timeout: float) -> bool:
            end = time.monotonic() + timeout
            while time.monotonic() < end:
                new.send(new.heartbeat())
                pump(link, 0.1)
                if done():
                    return True
            return False

        assert beat_new_until(lambda: not link.status.connected, 3.0)  # lost, not taken over
        assert link.counters.foreign >= 5 and link.counters.heartbeat_losses == 1
        assert beat_new_until(lambda: link.status.connected, 1.0)
        assert link.peer == new.sock.getsockname() and link.counters.reconnects == 1
        assert [e.kind for e in link.drain_events()] == ["lost", "connected"]
        cmds = [m for m in new.received(0.3) if m.get_type() == "COMMAND_LONG"]
        assert any(m.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL for m in cmds)
        old.send(old.heartbeat())  # the old address is a stranger now
        assert wait_for(lambda: link.poll() == [] and link.counters.foreign >= 6, 1.0)
        assert link.peer == new.sock.getsockname()
    finally:
        link.close()
        old.close()
        new.close()


def test_a_second_link_on_the_same_port_is_refused_and_the_first_keeps_it():
    """No SO_REUSEADDR: a second process (or link) on the port gets a clear error at start
    instead of silently taking the first one's datagrams."""
    from companion.io.instance import PortInUse

    port = free_udp_port()
    first = AutopilotLink(LinkConfig(url=f"udpin:127.0.0.1:{port}"), RealtimeClock())
    second = AutopilotLink(LinkConfig(url=f"udpin:127.0.0.1:{port}"), RealtimeClock())
    peer = Peer(port)
    try:
        assert first.open()
        with pytest.raises(PortInUse, match=rf"link.url: UDP port 127.0.0.1:{port} is already"):
            second.open()
        assert "another companion may be running" in str(PortInUse("link.url", ("h", 1)))
        connect(first, peer)  # the first still gets everything
        assert not second.is_open
    finally:
        first.close()
        second.close()
        peer.close()


def test_a_reopen_that_finds_the_port_taken_is_retried_not_fatal():
    from companion.io.instance import PortInUse

    port = free_udp_port()
    link = AutopilotLink(LinkConfig(url=f"udpin:127.0.0.1:{port}", reconnect_interval=0.1),
                         RealtimeClock())  # fmt: skip
    assert link.open()
    link.close()
    squatter = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    squatter.bind(("127.0.0.1", port))
    try:
        assert not link.open() and link.counters.io_errors == 1  # retried later
    finally:
        squatter.close()
    assert link.open()
    link.close()
    with pytest.raises(PortInUse):  # (a link never opened: fatal, the service cannot start)
        squatter = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        squatter.bind(("127.0.0.1", port))
        try:
            AutopilotLink(LinkConfig(url=f"udpin:127.0.0.1:{port}"), RealtimeClock()).open()
        finally:
            squatter.close()


def test_each_pass_reads_at_most_the_budget_and_the_rest_waits(udp_link):
    """A flood costs datagrams, not the loop pass: one poll reads at most
    link.read_budget_datagrams datagrams (here 16), counts the pass that stopped there, and
    the genuine ATTITUDE queued behind 100 junk datagrams comes on the 7th pass."""
    link, peer = udp_link
    link.cfg = replace(link.cfg, read_budget_datagrams=16)
    connect(link, peer)
    crowd = strangers(peer.dest[1], 4)
    try:
        for i in range(100):
            crowd[i % 4].raw(os.urandom(64))
        peer.send(peer.mav.attitude_encode(400, 0.02, 0.0, 0.0, 0.0, 0.0, 0.0))
        assert wait_for(lambda: len(link._waiting(0)) > 0, 1.0)
        time.sleep(0.1)  # all of them queued
        before, passes, samples = link.counters.datagrams, 0, []
        while not samples:
            n = link.counters.datagrams
            samples = link.poll()
            passes += 1
            assert link.counters.datagrams - n <= 16
            assert passes < 20
        assert passes == 7 and link.counters.datagrams - before == 101
        assert link.counters.foreign == 100 and link.counters.over_budget == 6
        assert samples[0].phi == pytest.approx(0.02)
    finally:
        for s in crowd:
            s.close()


def test_the_byte_budget_bounds_a_pass_too(udp_link):
    link, peer = udp_link
    link.cfg = replace(link.cfg, read_budget_bytes=4096)
    connect(link, peer)
    for _ in range(10):
        peer.raw(os.urandom(1400))  # junk from the peer's own address: framed, cheaply
    assert wait_for(lambda: len(link._waiting(0)) > 0, 1.0)
    time.sleep(0.1)
    n = link.counters.datagrams
    link.poll()
    assert link.counters.datagrams - n == 3 and link.counters.over_budget == 1  # 4200 bytes
    assert wait_for(lambda: link.poll() == [] and link.counters.datagrams - n == 10, 1.0)
    assert link.counters.bad_data >= 10 and link.status.connected


def test_datagrams_the_kernel_dropped_from_a_full_buffer_are_counted(udp_link):
    """SO_RXQ_OVFL: what a flood made the kernel drop is counted, not silently lost."""
    link, peer = udp_link
    connect(link, peer)
    link._conn.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    sent = 2000
    for _ in range(sent):
        peer.raw(os.urandom(32))
    time.sleep(0.1)
    n = link.counters.datagrams
    while link._waiting(0):
        link.poll()
    read = link.counters.datagrams - n
    assert 0 < read < sent and link.counters.kernel_dropped == 0  # (queued before the drops)
    peer.send(peer.heartbeat())  # the next datagram carries the socket's drop count
    assert wait_for(lambda: link.poll() == [] and link.counters.datagrams - n == read + 1, 1.0)
    assert link.counters.kernel_dropped == sent - read


# -- a noisy serial line -------------------------------------------------------------------------
def _noisy_serial_flight(seconds: float, destroy_heartbeats: bool, seed: int) -> dict:
    """An autopilot on a pty: ATTITUDE at 100 Hz and HEARTBEAT at 1 Hz, with ~13 kB/s of random
    bytes between the frames, and right before every HEARTBEAT a header that claims a long
    frame (what noise produces now and then: pymavlink's parser waited for it and dropped the
    HEARTBEAT inside).  ``destroy_heartbeats``: every HEARTBEAT after the first has a bit
    flipped as well.  The link is polled and housekept every 10 ms, as the service does."""
    rng = random.Random(seed)
    master, slave = os.openpty()
    tty.setraw(master)
    link = AutopilotLink(LinkConfig(url=os.ttyname(slave), heartbeat_timeout=1.5),
                         RealtimeClock())  # fmt: skip
    mav = encoder(1, 1)
    bogus = bytes((0xFD, 250, 0, 0, 0, 1, 1, mavlink.MAVLINK_MSG_ID_ATTITUDE, 0, 0))
    stats = {"attitudes": 0, "heartbeats": 0, "samples": 0, "lost_at": None}
    try:
        assert link.open()
        start = time.monotonic()
        for k in range(int(seconds * 100)):
            out = bytearray(rng.randbytes(rng.randrange(60, 200)))
            if k % 100 == 0:
                msg = mav.heartbeat_encode(2, mavlink.MAV_AUTOPILOT_PX4, 0, 4 << 16, 3)
                hb = bytearray(pack(mav, msg))
                if destroy_heartbeats and k:
                    hb[-1] ^= 0x01
                out += bogus + hb
                stats["heartbeats"] += 1
            roll = 0.001 * (k % 50)
            out += pack(mav, mav.attitude_encode(10 * k, roll, 0.0, 0.0, 0.0, 0.0, 0.0))
            stats["attitudes"] += 1
            os.write(master, bytes(out))
            time.sleep(max(0.0, start + 0.01 * (k + 1) - time.monotonic()))
            stats["samples"] += len(link.poll())
            link.housekeeping()
            if stats["lost_at"] is None and link.counters.heartbeat_losses:
                stats["lost_at"] = k / 100
        time.sleep(0.05)
        stats["samples"] += len(link.poll())
        stats["link"] = link.counters
        stats["status"] = link.status
    finally:
        link.close()
        os.close(master)
        os.close(slave)
    return stats


def test_serial_noise_does_not_end_the_flight():
    """Random bytes at ~13 kB/s on the serial line and a false frame start before every
    HEARTBEAT: the parser finds every frame right after the noise, the link stays up and the
    ATTITUDE samples keep flowing."""
    got = _noisy_serial_flight(3.5, destroy_heartbeats=False, seed=8)
    assert got["lost_at"] is None and got["status"].connected
    assert got["status"].heartbeats == got["heartbeats"] == 4
    assert got["samples"] >= got["attitudes"] - 2  # (the last may still be in the pty)
    assert got["link"].bad_data > 100


def test_attitude_alone_keeps_the_link_up_when_every_heartbeat_is_lost():
    """HEARTBEATs destroyed by noise after the first: ATTITUDE from the autopilot still proves
    the link alive (the flight is not ended by 'no heartbeat 1.5 s'); the link is declared lost
    only after 4 x heartbeat_timeout without a HEARTBEAT (6 s, longer than this flight)."""
    got = _noisy_serial_flight(3.5, destroy_heartbeats=True, seed=9)
    assert got["lost_at"] is None and got["status"].connected
    assert got["status"].heartbeats == 1
    assert got["samples"] >= got["attitudes"] - 2 and got["link"].bad_crc >= 3


# -- the service under a junk flood (lockstep: counted in steps of simulated time) ----------------
@dataclass
class FloodedAutopilot(FakeAutopilot):
    """The fake autopilot, and while :attr:`flooding`, before every lockstep step
    ``junk_per_step`` datagrams from ``n_strangers`` other ports -- random bytes, empty
    datagrams, valid HEARTBEATs and 91-degree ATTITUDEs with the autopilot's own ids -- so
    60 per 20 ms step is 3,000 a second of simulated time."""

    junk_per_step: int = 60
    n_strangers: int = 30
    flooding: bool = False
    junk_sent: int = 0

    def __post_init__(self) -> None:
        super().__post_init__()
        self.rng = random.Random(4)
        self.strangers = []
        for _ in range(self.n_strangers):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", 0))
            s.setblocking(False)
            self.strangers.append(s)
        self.spoof = encoder(1, 1)

    def _emit(self) -> None:
        if self.flooding:
            for i in range(self.junk_per_step):
                kind = i % 4
                if kind == 0:
                    data = self.rng.randbytes(self.rng.randrange(1, 280))
                elif kind == 1:
                    data = b""
                elif kind == 2:
                    data = pack(self.spoof, self.spoof.attitude_encode(
                        int(self.t * 1000), 1.6, 0.0, 0.0, 0.0, 0.0, 0.0))  # fmt: skip
                else:
                    data = pack(self.spoof, self.heartbeat())
                with contextlib.suppress(OSError):
                    self.strangers[i % self.n_strangers].sendto(data, ("127.0.0.1", self.peer_port))
                    self.junk_sent += 1
        super()._emit()

    def stop(self) -> None:
        super().stop()
        for s in self.strangers:
            s.close()

    def strangers_received(self) -> int:
        n = 0
        for s in self.strangers:
            with contextlib.suppress(BlockingIOError):
                while True:
                    s.recv(65536)
                    n += 1
        return n


@pytest.mark.parametrize("budget", [256, 8])
def test_a_junk_flood_costs_datagrams_not_cycles(tmp_path, budget):
    """3,000 junk datagrams per second of simulated time from 30 strangers while hovering:
    every lockstep step is still answered by exactly one control cycle (no step missed, which
    would make the autopilot free-run), every junk datagram is counted and dropped, no spoofed
    ATTITUDE reaches the controller and nothing is sent to a stranger.  With a budget of 8
    datagrams per pass the loop reads the flood over more passes (counted), still one cycle
    per step."""
    from companion.service.config import service_config_from_mapping
    from companion.service.service import Service

    link_port, mocap_port = free_udp_ports(2)
    cfg = service_config_from_mapping({
        "link": {"url": f"udpin:127.0.0.1:{link_port}", "clock": "lockstep",
                 "read_budget_datagrams": budget},
        "mocap": {"listen": f"127.0.0.1:{mocap_port}"},
        "sequence": {"auto_arm": True, "auto_takeoff": True},
        "logging": {"directory": str(tmp_path)},
        "spinup": {"enabled": False},  # the fake has no physics: it never lifts off,
        "failsafe": {"ground_contact": False},  # and its hold is on the ground
    })  # fmt: skip
    with FloodedAutopilot(link_port, mocap_port=mocap_port) as ap:
        svc = Service(cfg)
        rolls: list[float] = []
        on_attitude = svc.core.on_attitude
        svc.core.on_attitude = lambda s: rolls.append(s.phi) or on_attitude(s)
        thread = threading.Thread(target=svc.run, daemon=True)
        thread.start()
        try:
            assert wait_for(lambda: svc.core.mode.value == "hold", 20.0)
            t0, steps0, cycles0 = ap.t, len(ap.actuators), svc.stats.cycles
            rolls.clear()
            ap.flooding = True
            assert wait_for(lambda: ap.t - t0 >= 4.0, 60.0)
            ap.flooding = False
            t1, steps1, cycles1 = ap.t, len(ap.actuators), svc.stats.cycles
            assert wait_for(lambda: ap.t - t1 >= 0.5, 10.0)  # the last junk is read meanwhile
            c = svc.link.counters
            mode = svc.core.mode.value
        finally:
            svc.request_stop()
            thread.join(10.0)
        sent_to_strangers = ap.strangers_received()
    steps = steps1 - steps0
    assert abs(round((t1 - t0) / 0.02) - steps) <= 1  # time moved by steps only: no free run
    assert abs((cycles1 - cycles0) - steps) <= 2  # one cycle per step
    assert steps >= 200 and mode == "hold"
    assert c.foreign + c.kernel_dropped == ap.junk_sent and c.foreign > 0
    assert max(abs(r) for r in rolls) < 1e-6 and len(rolls) >= steps - 2
    assert sent_to_strangers == 0
    if budget == 8:
        assert c.over_budget > 0


def _bytewise_int32(n: int) -> float:
    """The float PX4 puts in PARAM_VALUE for the INT32 ``n`` (its bytes, reinterpreted)."""
    return struct.unpack("<f", struct.pack("<i", n))[0]


def test_param_value_decodes_px4_bytewise_integers_and_plain_floats():
    assert param_value(_bytewise_int32(4), mavlink.MAV_PARAM_TYPE_INT32) == 4
    assert param_value(_bytewise_int32(-3), mavlink.MAV_PARAM_TYPE_INT32) == -3
    assert param_value(_bytewise_int32(200), mavlink.MAV_PARAM_TYPE_UINT8) == 200
    assert param_value(0.25, mavlink.MAV_PARAM_TYPE_REAL32) == 0.25
    assert _bytewise_int32(4) != 4.0  # read as a float, the count would be a tiny number


def test_param_requests_go_out_by_name_and_answers_come_back_as_events(udp_link):
    link, peer = udp_link
    connect(link, peer)
    link.drain_events()
    peer.received()
    link.request(ParamRequest(("CA_ROTOR_COUNT", "CA_ROTOR0_KM")))
    reads = [m for m in peer.received() if m.get_type() == "PARAM_REQUEST_READ"]
    assert [(m.param_id, m.param_index) for m in reads] == [
        ("CA_ROTOR_COUNT", -1), ("CA_ROTOR0_KM", -1)
    ]  # fmt: skip
    assert all((m.target_system, m.target_component) == (1, 1) for m in reads)
    int32, real32 = mavlink.MAV_PARAM_TYPE_INT32, mavlink.MAV_PARAM_TYPE_REAL32
    peer.send(peer.mav.param_value_encode(b"CA_ROTOR_COUNT", _bytewise_int32(4), int32, 20, 3))
    peer.send(peer.mav.param_value_encode(b"CA_ROTOR0_KM", 0.05, real32, 20, 4))
    pump(link, 0.1)
    params = {e.detail: e.value for e in link.drain_events() if e.kind == "param"}
    assert params == {"CA_ROTOR_COUNT": 4.0, "CA_ROTOR0_KM": pytest.approx(0.05)}
