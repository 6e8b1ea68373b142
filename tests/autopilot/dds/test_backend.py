"""The DDS backend against an in-process fake PX4 bridge on 127.0.0.1 (tests/autopilot/dds/
fake_px4.py): samples, status, commands and acks, the motor stream and its keep-alive, loss."""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import pytest

from companion.autopilot.dds import messages
from companion.autopilot.dds.backend import (
    KEEPALIVE_PERIOD,
    PARAMS_UNAVAILABLE,
    DdsAutopilot,
    motor_controls,
    visual_odometry,
)
from companion.autopilot.dds.transport import Received
from companion.autopilot.interface import (
    DDS_RELEASES,
    ArmRequest,
    AutopilotConfig,
    ModeRequest,
    MotorCommand,
    ParamRequest,
)
from companion.autopilot.mavlink_link import LinkConfig
from companion.core.measurements import PositionSample
from companion.io.clock import LockstepClock, RealtimeClock
from tests.autopilot.dds.fake_px4 import NAV_OFFBOARD, FakePx4

DEADLINE = 20.0  # s: discovery on a loaded 2-core machine can take seconds


def pump(ap: DdsAutopilot, fake: FakePx4, done: Callable[[], bool], samples: list | None = None,
         motors: MotorCommand | None = None, timeout: float = DEADLINE) -> bool:  # fmt: skip
    """Step the fake and the backend (as the service would) until ``done()`` or ``timeout``."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        fake.step()
        got = ap.poll()
        if samples is not None:
            samples.extend(got)
        ap.housekeeping()
        if motors is not None:
            ap.send_motors(motors)
        if done():
            return True
        time.sleep(0.01)
    return False


@pytest.fixture
def pair(domain_id):
    made = []

    def make(release="1.16", namespace="", link_timeout=1.5, cfg_kw=None, **fake_kw):
        cfg = AutopilotConfig(
            backend="px4-dds", px4_version=release, namespace=namespace, domain_id=domain_id,
            link_timeout=link_timeout, **(cfg_kw or {}),
        )  # fmt: skip
        ap = DdsAutopilot(cfg, LinkConfig(), RealtimeClock())
        assert ap.open()
        fake = FakePx4(release, domain_id, namespace or None, **fake_kw)
        made.extend([ap, fake])
        return ap, fake

    yield make
    for thing in made:
        thing.close()


@pytest.mark.parametrize("release", DDS_RELEASES)
def test_status_and_attitude_samples(pair, release):
    ap, fake = pair(release)
    samples = []
    assert pump(ap, fake, lambda: ap.status.connected and samples, samples)
    events = ap.drain_events()
    assert events[0].kind == "connected"
    assert not ap.status.armed and ap.status.nav_state == 2 and not ap.status.offboard
    s = samples[-1]
    # FRD in NED -> the controller's FLU in (north, west, up): roll keeps its sign, pitch and
    # yaw flip, and so do q and r
    assert (s.phi, s.theta, s.psi) == pytest.approx((0.1, -0.2, -0.3), abs=1e-5)
    assert (s.p, s.q, s.r) == pytest.approx((0.01, -0.02, -0.03), abs=1e-6)
    assert s.t <= ap.clock.now()
    assert ap.last_attitude_ns > 0
    assert ap.counters.rejected() == dict.fromkeys(ap.counters.rejected(), 0)


def test_rates_from_odometry_when_angular_velocity_is_not_bridged(pair):
    ap, fake = pair("1.15", rates_topic="vehicle_odometry", rates=(0.5, -0.25, 0.125))
    samples = []
    assert pump(ap, fake, lambda: bool(samples), samples)
    assert (samples[-1].p, samples[-1].q, samples[-1].r) == pytest.approx((0.5, 0.25, -0.125))


def test_odometry_is_read_no_more_once_angular_velocity_comes(pair):
    ap, fake = pair("1.16")
    assert "vehicle_odometry" in ap.transport.readers
    samples = []
    assert pump(ap, fake, lambda: bool(samples), samples)
    assert "vehicle_odometry" not in ap.transport.readers
    ap.close()
    ap.open()  # a new participant reads it again until the rates come
    assert "vehicle_odometry" in ap.transport.readers


def test_no_attitude_sample_without_body_rates(pair):
    ap, fake = pair("1.16", rates_topic=None)
    samples = []
    assert pump(ap, fake, lambda: ap.status.connected and ap.counters.no_rates >= 3, samples)
    assert samples == [] and ap.counters.rejected()["no_rates"] >= 3


def test_bad_quaternion_is_counted_and_dropped(pair):
    ap, fake = pair("1.16", quaternion=[math.nan, 0.0, 0.0, 0.0])
    samples = []
    assert pump(ap, fake, lambda: ap.counters.bad_attitude >= 3, samples)
    fake.quaternion = [2.0, 0.0, 0.0, 0.0]  # not a rotation
    before = ap.counters.bad_attitude
    assert pump(ap, fake, lambda: ap.counters.bad_attitude >= before + 3, samples)
    assert samples == []
    assert ap.counters.rejected()["bad_attitude"] >= 6


def test_offboard_then_arm_then_motors(pair):
    ap, fake = pair("1.16")
    assert pump(ap, fake, lambda: ap.status.connected)
    idle = MotorCommand(0.0, (0.0, 0.0, 0.0, 0.0), stopped=True)
    # without the keep-alive PX4 refuses OFFBOARD
    ap.request(ModeRequest())
    assert pump(ap, fake, lambda: ap.last_ack(176) is not None)
    assert not ap.last_ack(176).accepted and not ap.status.offboard
    # with the idle stream running it accepts
    assert pump(ap, fake, lambda: len(fake.keepalives) >= 2, motors=idle)
    ap.request(ModeRequest())
    assert pump(ap, fake, lambda: ap.status.offboard, motors=idle)
    assert ap.last_ack(176).accepted
    cmd = fake.commands[-1]
    assert (cmd.command, cmd.param1, cmd.param2) == (176, 1.0, 6.0)
    assert cmd.from_external and (cmd.target_system, cmd.target_component) == (1, 1)
    assert (cmd.source_system, cmd.source_component) == (1, 191)
    assert pump(ap, fake, lambda: fake.nav_state == NAV_OFFBOARD and ap.status.nav_state == 14)
    ap.request(ArmRequest(True))
    assert pump(ap, fake, lambda: ap.status.armed, motors=idle)
    assert fake.commands[-1].command == 400 and fake.commands[-1].param1 == 1.0
    kinds = [e.kind for e in ap.drain_events()]
    assert "ack" in kinds and "mode" in kinds
    # idle: every motor NaN (stopped); the keep-alive asks for direct actuator control alone
    assert fake.motors and all(math.isnan(c) for c in fake.motors[-1])
    mode = fake.keepalives[-1]
    assert mode.direct_actuator
    assert not any((mode.position, mode.velocity, mode.acceleration, mode.attitude,
                    mode.body_rate, mode.thrust_and_torque))  # fmt: skip
    fly = MotorCommand(1.0, (0.2, 0.5, 1.5, -0.1))
    # idle samples written before may still arrive: wait for the first flying one
    assert pump(ap, fake, lambda: not math.isnan(fake.motors[-1][0]), motors=fly)
    got = fake.motors[-1]
    assert got[:4] == pytest.approx([0.2, 0.5, 1.0, 0.0])
    assert len(got) == 12 and all(math.isnan(c) for c in got[4:])
    ap.request(ArmRequest(False, force=True))
    assert pump(ap, fake, lambda: not fake.armed, motors=idle)
    assert fake.commands[-1].param2 == 21196.0


def test_the_keepalive_goes_out_after_the_motors_between_cycles(pair):
    """Nothing is written between an attitude and its motors: a keep-alive found due by
    send_motors is written by the housekeeping that follows the cycle."""
    ap, fake = pair("1.16")
    assert pump(ap, fake, lambda: ap.status.connected)
    ap.send_motors(MotorCommand(0.0, (0.0,) * 4, stopped=True))
    assert ap.counters.keepalives == 0 and ap.counters.sent == 1
    ap.housekeeping()
    assert ap.counters.keepalives == 1 and ap.counters.sent == 2
    ap.housekeeping()
    assert ap.counters.keepalives == 1  # once per due keep-alive
    assert pump(ap, fake, lambda: len(fake.keepalives) == 1 and bool(fake.motors))


def test_keepalive_period_follows_the_motor_stream(pair):
    """At 50 Hz of motor commands the keep-alive goes out every KEEPALIVE_PERIOD (10 Hz,
    above PX4's 2 Hz), and not at all once the motor stream stops."""
    ap, fake = pair("1.16")
    assert pump(ap, fake, lambda: ap.status.connected)
    now = [time.monotonic()]
    ap.wall = lambda: now[0]
    idle = MotorCommand(0.0, (0.0,) * 4, stopped=True)
    for _ in range(50):  # one second at 50 Hz, as the service runs it
        ap.send_motors(idle)
        ap.housekeeping()
        now[0] += 0.02
    assert ap.counters.keepalives == round(1.0 / KEEPALIVE_PERIOD)
    assert pump(ap, fake, lambda: len(fake.keepalives) >= 2)
    sent = ap.counters.keepalives
    now[0] += 5.0  # no motor command for 5 s: no keep-alive either
    fake.step()
    ap.poll()
    assert ap.counters.keepalives == sent


def test_link_loss_and_return(pair):
    ap, fake = pair("1.15")
    assert pump(ap, fake, lambda: ap.status.connected)
    ap.drain_events()
    fake.silent = True
    assert pump(ap, fake, lambda: not ap.status.connected)
    lost = ap.drain_events()
    assert [e.kind for e in lost] == ["lost"] and "no sample" in lost[0].detail
    fake.silent = False
    assert pump(ap, fake, lambda: ap.status.connected)
    assert ap.counters.heartbeat_losses == 1 and ap.counters.reconnects == 1


def test_link_lost_without_vehicle_status(pair):
    """Attitude still arrives, vehicle_status (armed, mode) does not: lost after 4 timeouts."""
    ap, fake = pair("1.16", link_timeout=0.5)
    assert pump(ap, fake, lambda: ap.status.connected)
    ap.drain_events()
    fake.publish_status = False
    samples = []
    assert pump(ap, fake, lambda: not ap.status.connected, samples)
    lost = ap.drain_events()
    assert [e.kind for e in lost] == ["lost"] and "no vehicle_status" in lost[0].detail
    assert samples  # the attitude kept coming until then


def test_namespace_topics(pair):
    ap, fake = pair("1.16", namespace="uav1")
    names = ap.transport.topic_names
    assert names["vehicle_status"] == "rt/uav1/fmu/out/vehicle_status_v1"
    assert names["actuator_motors"] == "rt/uav1/fmu/in/actuator_motors"
    assert pump(ap, fake, lambda: ap.status.connected)


def test_motor_controls():
    assert all(math.isnan(c) for c in motor_controls(MotorCommand(0, (0.5,) * 4, True), 12))
    got = motor_controls(MotorCommand(0, (0.25, math.inf, -1.0, 2.0)), 6)
    assert got[:4] == [0.25, 0.0, 0.0, 1.0] and all(math.isnan(c) for c in got[4:])


def test_lockstep_wakes_the_service_on_arrival(domain_id):
    """Lockstep: PX4's next attitude advances the clock, so the service must wake on it rather
    than read once per pass (which sleeps the loop's whole poll bound per step): DDS input has
    no descriptor, the backend's wait ends on the attitude."""
    from companion.io.clock import LockstepClock

    cfg = AutopilotConfig(backend="px4-dds", px4_version="1.16", domain_id=domain_id)
    ap = DdsAutopilot(cfg, LinkConfig(), LockstepClock())
    fake = FakePx4("1.16", domain_id)
    try:
        assert ap.open() and not ap.reads_late and ap.fileno() is None
        assert not ap.wait(0.0)  # nothing yet
        end = time.monotonic() + DEADLINE
        woke = False
        while not woke and time.monotonic() < end:
            fake.step()
            woke = ap.wait(0.05)
        assert woke
        samples = []
        assert pump(ap, fake, lambda: bool(samples), samples)
        assert ap.clock.now() > 0.0  # the attitude's time is the service's time
    finally:
        ap.close()
        fake.close()


def test_realtime_reads_once_per_cycle(pair):
    ap, _ = pair()
    assert ap.reads_late and ap.fileno() is None


def test_lockstep_keepalive_follows_simulated_time(domain_id):
    """Lockstep runs faster than the wall clock: the keep-alive is due every KEEPALIVE_PERIOD
    of the service (PX4's) time, however little wall time passes."""
    from companion.io.clock import LockstepClock

    cfg = AutopilotConfig(backend="px4-dds", px4_version="1.16", domain_id=domain_id)
    clock = LockstepClock()
    ap = DdsAutopilot(cfg, LinkConfig(), clock, wall=lambda: 100.0)  # the wall clock stands
    try:
        assert ap.open()
        idle = MotorCommand(0.0, (0.0,) * 4, stopped=True)
        for i in range(50):  # one simulated second at 50 Hz
            clock.observe(0.02 * (i + 1))
            ap.send_motors(idle)
            ap.housekeeping()
        assert ap.counters.keepalives == round(1.0 / KEEPALIVE_PERIOD)
    finally:
        ap.close()


def test_out_of_order_and_stale_attitude_is_counted_and_dropped(pair):
    """By PX4's time: an attitude not after the newest accepted one (a duplicate, a reordered
    or replayed sample) and one far behind PX4's newest time on the other topics are dropped."""
    ap, fake = pair("1.16", clock_us=10_000_000)
    samples = []
    assert pump(ap, fake, lambda: bool(samples), samples)
    n = len(samples)
    fake.clock_us = 9_995_000  # 5 ms back: every topic, so not stale, but out of order
    assert pump(ap, fake, lambda: ap.counters.out_of_order >= 3, samples)
    assert len(samples) == n and ap.counters.stale == 0
    fake.clock_us, fake.attitude_lag_us = 10_050_000, 500_000  # attitude 0.5 s behind the rates
    assert pump(ap, fake, lambda: ap.counters.stale >= 3, samples)
    assert len(samples) == n
    rejected = ap.counters.rejected()
    assert rejected["out_of_order"] >= 3 and rejected["stale"] >= 3
    fake.attitude_lag_us = 0  # in order and fresh again: accepted
    fake.clock_us = 10_060_000
    assert pump(ap, fake, lambda: len(samples) > n, samples)
    assert ap.counters.clock_ahead == 0 and ap.counters.clock_restarts == 0


def test_link_loss_forgets_px4_time(pair):
    """PX4 may reboot while the link is down: after a loss its restarted clock is accepted."""
    ap, fake = pair("1.16", link_timeout=0.3, clock_us=50_000_000)
    samples = []
    assert pump(ap, fake, lambda: bool(samples), samples)
    before = ap.counters.out_of_order
    fake.silent = True
    assert pump(ap, fake, lambda: not ap.status.connected)
    fake.silent, fake.clock_us = False, 1_000_000
    n = len(samples)
    assert pump(ap, fake, lambda: len(samples) > n, samples)
    assert ap.counters.out_of_order == before


def test_another_writer_of_actuator_motors_is_reported(pair, domain_id):
    """PX4 applies every writer's ActuatorMotors: the backend says when another appears and
    when it is gone (a "warning" event each time), and keeps its own stream."""
    from companion.autopilot.dds import topics
    from companion.autopilot.dds.transport import DdsTransport

    ap, fake = pair("1.16")
    now = [0.0]
    ap.wall = lambda: now[0]

    def look() -> list[str]:
        now[0] += 2.0  # past the check period
        ap.housekeeping()
        return [e.detail for e in ap.drain_events() if e.kind == "warning"]

    assert look() == [] and ap.counters.other_motor_writers == 0
    other = DdsTransport("1.16", domain_id=domain_id, inputs=(), outputs=(topics.ACTUATOR_MOTORS,))
    try:
        seen: list[str] = []
        end = time.monotonic() + DEADLINE
        while not seen and time.monotonic() < end:
            seen = look()
            time.sleep(0.05)
        assert seen and "1 other DDS writer(s) of actuator_motors" in seen[0]
        assert look() == []  # said once while it lasts
    finally:
        other.close()
    seen = []
    end = time.monotonic() + DEADLINE
    while not seen and time.monotonic() < end:
        seen = look()
        time.sleep(0.05)
    assert seen == ["no other DDS writer of actuator_motors any more"]
    assert ap.counters.other_motor_writers == 0


def _warnings_until(ap, done, fake=None, seconds: float = DEADLINE) -> list[str]:
    """Housekeeping (past the check period each time) until ``done(warnings)`` or ``seconds``."""
    now, seen = [0.0], []
    ap.wall = lambda: now[0]
    end = time.monotonic() + seconds
    while not done(seen) and time.monotonic() < end:
        if fake is not None:
            fake.step()
            ap.poll()
        now[0] += 2.0
        ap.housekeeping()
        seen += [e.detail for e in ap.drain_events() if e.kind == "warning"]
        time.sleep(0.05)
    return seen


@pytest.mark.parametrize(
    ("px4", "px4_namespace", "ours", "our_namespace", "published"),
    [
        ("1.15", None, "1.16", "", "rt/fmu/out/vehicle_status"),  # a v1.15 bridge, 1.16 here
        ("1.16", None, "1.15", "", "rt/fmu/out/vehicle_status_v1"),
        ("1.16", "uav1", "1.16", "", "rt/uav1/fmu/out/vehicle_status_v1"),  # its namespace
    ],
)
def test_a_bridge_of_another_release_or_namespace_is_named(
    domain_id, px4, px4_namespace, ours, our_namespace, published
):
    """Nothing of PX4's would match, so the link would look dead: the backend says which name
    PX4 publishes and which keys choose the one read here, once."""
    cfg = AutopilotConfig(backend="px4-dds", px4_version=ours, namespace=our_namespace,
                          domain_id=domain_id)  # fmt: skip
    ap = DdsAutopilot(cfg, LinkConfig(), RealtimeClock())
    fake = FakePx4(px4, domain_id, px4_namespace)
    try:
        assert ap.open()
        seen = _warnings_until(ap, lambda w: any("vehicle_status" in x for x in w), fake)
        (status,) = [x for x in seen if x.startswith(published + " is published")]
        assert f"autopilot.px4_version {ours}" in status and "autopilot.namespace" in status
        assert not ap.status.connected  # nothing of PX4's matched
        again = _warnings_until(ap, lambda w: False, fake, seconds=1.0)  # said once
        assert not [x for x in again if "vehicle_status" in x]
    finally:
        ap.close()
        fake.close()


def test_another_vehicles_namespace_says_nothing_while_ours_arrives(pair, domain_id):
    ap, fake = pair("1.16", namespace="uav1")
    other = FakePx4("1.16", domain_id, "uav2")
    try:
        assert pump(ap, fake, lambda: ap.status.connected)
        # discovery has time to see uav2's topics
        seen = _warnings_until(ap, lambda w: False, fake, seconds=3.0)
        assert not [x for x in seen if "is published" in x]
        assert "rt/uav2/fmu/out/vehicle_status_v1" in ap.transport.other_topics()
    finally:
        other.close()


def test_parameters_are_not_available_over_dds_and_it_says_so():
    cfg = AutopilotConfig(backend="px4-dds", px4_version="1.16")
    ap = DdsAutopilot(cfg, LinkConfig(), RealtimeClock())
    ap.request(ParamRequest(("CA_ROTOR_COUNT",)))
    (event,) = ap.drain_events()
    assert event.kind == "params_unavailable" and event.detail == PARAMS_UNAVAILABLE
    assert "geometry not available over DDS" in event.detail


# -- mocap to PX4's estimator: vehicle_visual_odometry ---------------------------------------------
@pytest.mark.parametrize("release", DDS_RELEASES)
def test_visual_odometry_of_a_mocap_sample(release):
    cls = messages.idl_type(release, "VehicleOdometry")
    msg = visual_odometry(cls, PositionSample(2.5, 1.0, 2.0, 3.0), 1_234_567, 257, 0.0004)
    assert type(msg) is cls and cls.deserialize(msg.serialize()).position == msg.position
    assert msg.timestamp == 0 and msg.timestamp_sample == 1_234_567
    assert msg.pose_frame == cls.POSE_FRAME_NED
    # world (north, west, up) -> NED: north kept, west and up flip
    assert list(msg.position) == [1.0, -2.0, -3.0]
    assert msg.velocity_frame == cls.VELOCITY_FRAME_UNKNOWN
    for name in ("q", "velocity", "angular_velocity", "orientation_variance", "velocity_variance"):
        assert all(math.isnan(v) for v in getattr(msg, name)), name
    assert list(msg.position_variance) == pytest.approx([0.0004] * 3)
    assert msg.reset_counter == 1  # modulo 256
    assert msg.quality == 100


def connected_and_quiet(ap: DdsAutopilot, fake) -> float:
    """Pump until attitude samples arrive, silence the fake; the newest sample's service time."""
    samples = []
    assert pump(ap, fake, lambda: ap.status.connected and bool(samples), samples)
    fake.silent = True
    end = time.monotonic() + 0.3
    while time.monotonic() < end:  # whatever was still on its way
        fake.step()
        samples.extend(ap.poll())
        time.sleep(0.01)
    return samples[-1].t


@pytest.mark.parametrize("release", DDS_RELEASES)
def test_accepted_mocap_reaches_px4_on_its_clock(pair, release):
    ap, fake = pair(release, clock_us=7_000_000, cfg_kw={"mocap_position_std": 0.002})
    assert ap.transport.topic_names["vehicle_visual_odometry"] == (
        "rt/fmu/in/vehicle_visual_odometry"
    )
    t0 = connected_and_quiet(ap, fake)
    ap.send_position(PositionSample(t0 + 0.0125, 0.5, -0.25, 1.5), reset_counter=3)
    assert pump(ap, fake, lambda: bool(fake.visual_odometry))
    (msg,) = fake.visual_odometry
    # the attitude stamped 7 s (PX4) arrived at t0 (service): 12.5 ms later is 7.0125 s
    assert msg.timestamp == 0 and msg.timestamp_sample == 7_012_500
    assert list(msg.position) == pytest.approx([0.5, 0.25, -1.5])
    assert math.isnan(msg.q[0]) and all(math.isnan(v) for v in msg.velocity)
    assert list(msg.position_variance) == pytest.approx([4e-6] * 3)
    assert msg.reset_counter == 3 and msg.pose_frame == 1
    assert ap.counters.positions_sent == 1


def test_positions_are_sent_at_the_configured_rate(pair):
    ap, fake = pair("1.16", clock_us=1_000_000, cfg_kw={"forward_mocap_rate": 50.0})
    t0 = connected_and_quiet(ap, fake)
    for i in range(1, 21):  # 100 Hz of sample time for 0.2 s
        ap.send_position(PositionSample(t0 + 0.01 * i, 0.0, 0.0, 1.0), reset_counter=0)
    assert pump(ap, fake, lambda: len(fake.visual_odometry) >= 10)
    time.sleep(0.2)
    fake.step()
    assert ap.counters.positions_sent == 10 and ap.counters.positions_skipped == 10
    stamps = [m.timestamp_sample for m in fake.visual_odometry]
    assert len(stamps) == 10
    assert [b - a for a, b in zip(stamps, stamps[1:], strict=False)] == [20_000] * 9


def test_no_position_before_px4s_clock_is_known(pair):
    ap, fake = pair("1.16", rates_topic=None)  # no rates: no attitude is ever accepted
    assert pump(ap, fake, lambda: ap.status.connected)
    ap.send_position(PositionSample(ap.clock.now(), 0.0, 0.0, 1.0), reset_counter=0)
    assert ap.counters.positions_unmapped == 1 and ap.counters.positions_sent == 0


def test_forward_mocap_off_writes_no_visual_odometry(pair):
    ap, fake = pair("1.16", cfg_kw={"forward_mocap": False})
    assert "vehicle_visual_odometry" not in ap.transport.writers
    t0 = connected_and_quiet(ap, fake)
    ap.send_position(PositionSample(t0, 0.0, 0.0, 1.0), reset_counter=0)
    assert ap.counters.positions_sent == 0 and ap.counters.sent == 0


@pytest.mark.parametrize("lockstep", [False, True])
def test_the_reaction_time_starts_as_on_the_mavlink_link(lockstep):
    """The start of attitude in -> motors out (``last_attitude_ns``): in realtime the sample's
    arrival (5 ms before it was taken here), in lockstep its take by the service, as the MAVLink
    link's read of the datagram (no wake-up before it counted on either)."""
    clock = LockstepClock() if lockstep else RealtimeClock()
    ap = DdsAutopilot(AutopilotConfig(backend="px4-dds"), LinkConfig(), clock)
    now = time.monotonic()
    r = Received(data=None, source_time_ns=0, taken_at=now, arrived_at=now - 0.005)
    before = time.perf_counter_ns()
    start = ap._attitude_in_ns(r)
    age_ms = (time.perf_counter_ns() - start) / 1e6
    if lockstep:
        assert start >= before and age_ms < 5.0
    else:
        assert 5.0 <= age_ms < 50.0


# -- one autopilot: link.target_system ------------------------------------------------------------
def test_a_status_of_another_system_is_counted_dropped_and_named_once(pair):
    """Only link.target_system's vehicle_status is the autopilot's: another's never connects
    the link, and the warning names the system id seen and the key to set."""
    ap, fake = pair("1.16", system_id=42, armed=True, nav_state=NAV_OFFBOARD)
    assert pump(ap, fake, lambda: ap.counters.other_system >= 5)
    assert not ap.status.connected and not ap.status.armed
    warnings = [e.detail for e in ap.drain_events() if e.kind == "warning"]
    assert warnings == [
        "vehicle_status of system 42 dropped: the autopilot is system 1 (link.target_system); "
        "if this vehicle's PX4 has MAV_SYS_ID 42, set link.target_system = 42"
    ]
    assert ap.counters.rejected()["other_system"] >= 5


def test_another_systems_status_changes_nothing_and_never_retargets_commands(pair, domain_id):
    """A second vehicle on the domain (system 42, disarmed) beside ours (system 1, armed in
    OFFBOARD): armed, nav_state and the target of every command stay ours."""
    ap, fake = pair("1.16", armed=True, nav_state=NAV_OFFBOARD)
    other = FakePx4("1.16", domain_id, system_id=42)
    try:
        assert pump(ap, fake, lambda: ap.status.connected)
        ap.drain_events()
        end = time.monotonic() + DEADLINE
        while ap.counters.other_system < 10 and time.monotonic() < end:
            other.step()
            fake.step()
            ap.poll()
            assert ap.status.armed and ap.status.nav_state == NAV_OFFBOARD
            time.sleep(0.01)
        assert ap.counters.other_system >= 10
        assert not [e for e in ap.drain_events() if e.kind == "mode"]
        ap.request(ArmRequest(False))
        assert pump(ap, fake, lambda: bool(fake.commands))
        assert (fake.commands[-1].target_system, fake.commands[-1].target_component) == (1, 1)
    finally:
        other.close()


def test_an_ack_addressed_to_another_system_is_foreign_and_changes_nothing(pair):
    """PX4 acks a ground station's commands too: an ACCEPTED arm addressed to system 99 while
    this backend's own arm is outstanding is not its answer."""
    ap, fake = pair("1.16", ack_target=(99, 190), ack_result=0)
    assert pump(ap, fake, lambda: ap.status.connected)
    ap.request(ArmRequest(True))
    assert pump(ap, fake, lambda: ap.counters.foreign_acks >= 1)
    assert ap.last_ack(400) is None and not ap.status.armed
    fake.ack_target = (1, 192)  # this system, another component
    ap.request(ArmRequest(True))
    assert pump(ap, fake, lambda: ap.counters.foreign_acks >= 2)
    assert ap.last_ack(400) is None and not ap.status.armed
    fake.ack_target = None  # to the command's source, as PX4 answers
    ap.request(ArmRequest(True))
    assert pump(ap, fake, lambda: ap.last_ack(400) is not None)
    assert ap.last_ack(400).accepted and ap.counters.foreign_acks == 2


# -- PX4's clock: future stamps, restarts, lockstep jumps ----------------------------------------
def _flowing(ap, fake, samples: list, more: int = 20) -> bool:
    """Pump until ``more`` further attitude samples have been accepted."""
    n = len(samples)
    return pump(ap, fake, lambda: len(samples) >= n + more, samples)


def test_a_future_stamp_on_any_topic_is_dropped_and_blocks_nothing(pair):
    """A vehicle_status stamped 2**63 (this system, armed in OFFBOARD) and an attitude 20 s
    ahead of PX4: both counted in clock_ahead and dropped; PX4's attitudes keep coming."""
    ap, fake = pair("1.16")
    samples: list = []
    assert pump(ap, fake, lambda: ap.status.connected and bool(samples), samples)
    fake.write_status(2**63, armed=True, nav_state=NAV_OFFBOARD)
    fake.write_attitude(fake._now_us() + 20_000_000)
    assert pump(ap, fake, lambda: ap.counters.clock_ahead >= 3, samples)
    assert _flowing(ap, fake, samples)
    assert not ap.status.armed and ap.status.nav_state == 2
    assert ap.counters.stale == 0 and ap.counters.clock_restarts == 0
    assert all(abs(s.phi - 0.1) < 1e-4 for s in samples)  # never the forged level attitude
    assert ap.counters.rejected()["clock_ahead"] == ap.counters.clock_ahead


def test_a_px4_rebooting_within_the_link_timeout_is_followed(pair):
    """PX4's clock starts again from zero with no gap long enough to lose the link: the
    restart is counted, said once, and PX4's new attitudes are accepted."""
    ap, fake = pair("1.16", clock_offset_us=600_000_000)  # up for 10 minutes
    samples: list = []
    assert pump(ap, fake, lambda: ap.status.connected and bool(samples), samples)
    ap.drain_events()
    fake.reboot()
    assert pump(ap, fake, lambda: ap.counters.clock_restarts == 1, samples)
    assert _flowing(ap, fake, samples)
    warnings = [e.detail for e in ap.drain_events() if e.kind == "warning"]
    assert warnings == ["PX4's clock restarted or stepped (a reboot or a time-sync step; "
                        "1 so far): following the new one"]  # fmt: skip
    assert ap.counters.heartbeat_losses == 0 and ap.counters.clock_restarts == 1


def test_lockstep_one_attitude_cannot_jump_the_service_clock(domain_id):
    """Lockstep: an attitude stamped 2**64 - 1 never becomes the service's time, while
    connected nor as the first sample after a link loss."""
    cfg = AutopilotConfig(backend="px4-dds", px4_version="1.16", domain_id=domain_id,
                          link_timeout=0.3)  # fmt: skip
    ap = DdsAutopilot(cfg, LinkConfig(), LockstepClock())
    fake = FakePx4("1.16", domain_id)
    try:
        assert ap.open()
        samples: list = []
        assert pump(ap, fake, lambda: ap.status.connected and bool(samples), samples)
        fake.write_attitude(2**64 - 1)
        assert pump(ap, fake, lambda: ap.counters.clock_ahead >= 2, samples)
        assert _flowing(ap, fake, samples)
        assert ap.clock.now() < 1e7  # PX4's (monotonic) seconds, not 1.8e13
        fake.silent = True
        assert pump(ap, fake, lambda: not ap.status.connected, samples)
        fake.write_attitude(2**64 - 1)  # the first sample after the loss
        fake.silent = False
        assert _flowing(ap, fake, samples)
        assert ap.clock.now() < 1e7 and max(s.t for s in samples) < 1e7
        assert ap.counters.clock_ahead >= 3
    finally:
        ap.close()
        fake.close()


def test_battery_warnings_map_as_the_mavlink_side_maps_them_and_the_worst_battery_counts():
    from companion.autopilot.dds.backend import battery_level
    from companion.core.measurements import BATTERY_LEVELS, BatterySample, worst_battery

    levels = {w: BATTERY_LEVELS[battery_level(w)] for w in (0, 1, 2, 3, 4, 6, 7, 9)}
    assert levels == {0: "ok", 1: "low", 2: "critical", 3: "emergency", 4: "failed",
                      6: "failed", 7: "ok", 9: "low"}  # fmt: skip
    a, b = BatterySample(1.0, 0, 0.6, 16.0), BatterySample(0.5, 2, 0.05, 14.0)
    assert worst_battery({0: a, 1: b}) is b and worst_battery({}) is None
