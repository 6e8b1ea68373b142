"""``sitl serve --interface px4-dds`` against a bounded in-process DDS client on 127.0.0.1: the
companion's topics and types (companion.autopilot.dds.topics), OFFBOARD and arming by
vehicle_command, lockstep on every actuator_motors, the keep-alive's loss failing safe to a land."""

from __future__ import annotations

import math
import threading
import time

import pytest

from companion.autopilot.dds.transport import DdsTransport
from companion.autopilot.interface import DDS_RELEASES
from lab.bench_server import ServerProcess
from sitl.dds_server import DdsServer, DdsServerConfig
from sitl.plant.vehicle import load_vehicle
from sitl.px4.commander import AutopilotConfig, command_from_pwm, pwm_us, scaled_sensors
from sitl.px4.dds_face import DdsFace
from sitl.server import next_step_end

WAIT_S = 20.0
PERIOD = 0.02
NAV_LOITER, NAV_OFFBOARD, NAV_LAND = 4, 14, 18
DISARMED, ARMED = 1, 2


class Client:
    """The companion's side: reads what PX4 publishes, writes what PX4 subscribes to."""

    def __init__(self, version: str, domain_id: int) -> None:
        self.tr = DdsTransport(version, domain_id=domain_id)
        self.held: dict[str, list] = {name: [] for name in self.tr.readers}

    def wait_matched(self) -> None:
        deadline = time.monotonic() + WAIT_S
        while not all(
            self.tr.matched(t) for t in ("actuator_motors", "vehicle_command", "vehicle_status")
        ):
            assert time.monotonic() < deadline, "the SITL's topics never matched"
            time.sleep(0.01)

    def until(self, topic: str, pred, what: str):
        """The first sample of ``topic`` (held or arriving) for which ``pred`` holds."""
        deadline = time.monotonic() + WAIT_S
        while True:
            for name, samples in self.tr.poll().items():
                self.held[name].extend(r.data for r in samples)
            for i, d in enumerate(self.held[topic]):
                if pred(d):
                    del self.held[topic][: i + 1]
                    return d
            self.held[topic].clear()
            assert time.monotonic() < deadline, f"no {topic} with {what}"
            self.tr.wait(0.05)

    def keepalive(self) -> None:
        self.tr.write("offboard_control_mode", self.tr.new("offboard_control_mode",
                                                           direct_actuator=True))  # fmt: skip

    def motors(self, c) -> None:
        control = [*c, *([math.nan] * (12 - len(c)))]
        self.tr.write("actuator_motors", self.tr.new("actuator_motors", control=control))

    def command(self, command: int, p1: float, p2: float = 0.0) -> int:
        cmd = self.tr.new("vehicle_command", command=command, param1=p1, param2=p2,
                          target_system=1, target_component=1, source_system=1,
                          source_component=191, from_external=True)  # fmt: skip
        self.tr.write("vehicle_command", cmd)
        ack = self.until("vehicle_command_ack", lambda a: a.command == command, "the ack")
        return ack.result

    def close(self) -> None:
        self.tr.close()


@pytest.fixture
def sitl(request, domain_id):
    version = request.param
    cfg = AutopilotConfig(
        sensors=scaled_sensors(0.0), position_noise=0.0, velocity_noise=0.0,
        offboard_loss_timeout=0.5,
    )  # fmt: skip
    server = DdsServer(
        DdsServerConfig(px4_version=version, domain_id=domain_id, clock="lockstep",
                        mocap_target=None, quiet=True, duration=120.0, autopilot=cfg,
                        lockstep_timeout=60.0),
        out=lambda _s: None,
    )  # fmt: skip
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    client = Client(version, domain_id)
    try:
        yield server, client
    finally:
        client.close()
        server.stop()
        thread.join(timeout=10.0)
    assert not thread.is_alive()


def step(client: Client, server: DdsServer, c, keepalive: bool = True):
    """One lockstep step: keep-alive, motors; returns the attitude stamped at its end."""
    steps = server.autopilot.steps  # the server waits for these motors: no race
    expected = next_step_end(steps, round(PERIOD * 1000)) * 1000
    if keepalive:
        client.keepalive()
    client.motors(c)
    return client.until("vehicle_attitude", lambda a: a.timestamp == expected, f"t={expected}")


@pytest.mark.parametrize("sitl", DDS_RELEASES, indirect=True)
def test_offboard_flight_over_dds_in_lockstep_and_the_keepalive_loss_lands(sitl):
    server, client = sitl
    client.wait_matched()
    names = server.transport.topic_names
    suffix = "" if server.transport.px4_version == "1.15" else "_v1"  # VehicleStatus v1 from 1.16
    assert names["vehicle_status"] == f"rt/fmu/out/vehicle_status{suffix}"
    st = client.until("vehicle_status", lambda s: True, "any")
    assert (st.nav_state, st.arming_state, st.system_id) == (NAV_LOITER, DISARMED, 1)
    # no keep-alive yet: OFFBOARD refused
    assert client.command(176, 1.0, 6.0) == 1  # TEMPORARILY_REJECTED
    stopped = [math.nan] * 4
    t0 = server.autopilot.t
    for _ in range(50):  # 1 s of simulated time, one step per actuator_motors
        att = step(client, server, stopped)
    assert server.autopilot.t == pytest.approx(t0 + 1.0)
    assert att.timestamp_sample <= att.timestamp
    assert client.command(176, 1.0, 6.0) == 0
    assert client.until("vehicle_status", lambda s: s.nav_state == NAV_OFFBOARD, "OFFBOARD")
    assert client.command(400, 1.0) == 0
    assert client.until("vehicle_status", lambda s: s.arming_state == ARMED, "armed")
    climb = [float(x) * 1.05 for x in load_vehicle("paper").hover_command()]
    for _ in range(50):
        step(client, server, climb)
    assert not server.autopilot.plant.on_ground
    assert server.autopilot.core.applied == pytest.approx(climb)
    out = client.until("actuator_outputs", lambda o: o.output[0] > 1100, "motors running")
    assert out.noutputs == 4
    assert [command_from_pwm(x) for x in out.output[:4]] == pytest.approx(climb, abs=1e-4)
    # a roll to the right is positive in FRD / NED
    server.autopilot.plant.set_state(euler=(0.05, 0.0, 0.0))
    step(client, server, climb)
    att = step(client, server, climb)
    w, x = att.q[0], att.q[1]
    assert 2.0 * math.atan2(x, w) == pytest.approx(0.05, abs=0.02)
    # motors keep coming, the keep-alive stops: after COM_OF_LOSS_T, the failsafe lands
    for _ in range(30):
        step(client, server, climb, keepalive=False)
    st = client.until("vehicle_status", lambda s: s.nav_state == NAV_LAND, "AUTO.LAND")
    assert st.failsafe
    for _ in range(600):
        step(client, server, climb, keepalive=False)
        if not server.autopilot.armed:
            break
    assert client.until("vehicle_status", lambda s: s.arming_state == DISARMED, "disarmed")
    plant = server.autopilot.plant
    assert plant.on_ground and not plant.crashed and server.autopilot.flights_completed == 1
    assert server.face.counters.keepalives >= 100 and server.write_errors == 0


def test_face_refuses_foreign_and_unknown_commands_and_maps_nan_to_a_stopped_motor():
    from sitl.px4.commander import Commander

    face = DdsFace(Commander(load_vehicle("paper")), "1.16")
    cmd = face.new("vehicle_command", command=400, param1=1.0, target_system=7)
    assert face.handle("vehicle_command", cmd) == []
    assert face.counters.other_target == 1
    cmd = face.new("vehicle_command", command=31000, target_system=1, source_system=1)
    ((topic, ack),) = face.handle("vehicle_command", cmd)
    assert topic == "vehicle_command_ack" and ack.result == 3 and ack.command == 31000
    face.handle("offboard_control_mode", face.new("offboard_control_mode", position=True))
    assert face.counters.unsupported_offboard == 1 and face.counters.keepalives == 0
    keepalive = face.new("offboard_control_mode", direct_actuator=True)
    for _ in range(50):
        face.handle("offboard_control_mode", keepalive)
        for _ in face.core.run_to(face.core.t + PERIOD):
            pass

    def command(number: int, p1: float, p2: float = 0.0) -> int:
        cmd = face.new("vehicle_command", command=number, param1=p1, param2=p2,
                       target_system=1, source_system=5, source_component=191)  # fmt: skip
        ((_, ack),) = face.handle("vehicle_command", cmd)
        # addressed to the command's source, as PX4's commander answers
        assert (ack.command, ack.target_system, ack.target_component) == (number, 5, 191)
        return ack.result

    assert command(420, 101.0, 1.0) == 2  # INJECT_FAILURE DENIED: no --failure-injection
    assert command(176, 0.0, 6.0) == 2  # DENIED: no custom-mode flag
    assert command(176, 1.0, 6.0) == 0 and command(400, 1.0) == 0
    face.handle("actuator_motors", face.new("actuator_motors", control=[0.5, math.nan] + [0] * 10))
    assert face.core.motor_commands() == (0.5, 0.0, 0.0, 0.0)
    assert face.counters.motors_applied == 1
    st = face.status()[1]
    assert (st.nav_state, st.arming_state) == (NAV_OFFBOARD, ARMED)
    outputs = dict(face.state())["actuator_outputs"]
    assert outputs.output[0] == pwm_us(0.0)  # nothing applied yet


def test_sitl_serve_px4_dds_realtime_as_a_user_runs_it(domain_id):
    """The command line in a child process, on the wall clock: the keep-alive at 10 Hz for a
    second allows OFFBOARD and arming; its loss fails safe (AUTO.LAND), and armed on the ground
    without a take-off the vehicle disarms after COM_DISARM_PRFLT (10 s)."""
    args = ["--interface", "px4-dds", "--px4-version", "1.16", "--dds-domain-id",
            str(domain_id), "--no-mocap", "--offboard-loss-timeout", "0.5",
            "--duration", "60"]  # fmt: skip
    client = Client("1.16", domain_id)
    with ServerProcess(args) as server:
        client.wait_matched()
        st = client.until("vehicle_status", lambda s: True, "any")
        assert (st.nav_state, st.arming_state) == (NAV_LOITER, DISARMED)
        for _ in range(12):
            client.keepalive()
            client.motors([math.nan] * 4)
            time.sleep(0.1)
        client.keepalive()
        assert client.command(176, 1.0, 6.0) == 0
        client.keepalive()
        assert client.command(400, 1.0) == 0
        st = client.until("vehicle_status", lambda s: s.arming_state == ARMED, "armed")
        assert st.nav_state == NAV_OFFBOARD
        att = client.until("vehicle_attitude", lambda a: a.timestamp > 0, "a stamp")
        assert math.isclose(sum(x * x for x in att.q), 1.0, rel_tol=1e-5)
        # no keep-alive: the failsafe; never airborne, COM_DISARM_PRFLT disarms
        st = client.until("vehicle_status", lambda s: s.failsafe, "the failsafe")
        assert st.nav_state == NAV_LAND
        client.until("vehicle_status", lambda s: s.arming_state == DISARMED, "disarmed")
        assert server.proc.running()
    client.close()
    assert server.returncode == 0, server.log()


def test_odometry_carries_the_rates_and_stock_bridging_leaves_angular_velocity_out():
    from sitl.px4.commander import Commander

    for bridged in (True, False):
        core = Commander(load_vehicle("paper"), AutopilotConfig(sensors=scaled_sensors(0.0)))
        core.plant.set_state(position=(1.0, 2.0, 3.0), velocity=(0.1, 0.2, 0.3), rates=(0.3, 0, 0))
        for _ in core.run_to(0.05):
            pass
        face = DdsFace(core, "1.15", angular_velocity=bridged)
        samples = dict(face.state())
        assert ("vehicle_angular_velocity" in samples) is bridged
        odo = samples["vehicle_odometry"]
        x, y, z = core.plant.frame_position()
        assert list(odo.position) == pytest.approx([x, -y, -z], abs=1e-5)  # NED
        vx, vy, vz = core.plant.velocity
        assert list(odo.velocity) == pytest.approx([vx, -vy, -vz], abs=1e-5)
        assert (odo.pose_frame, odo.velocity_frame) == (1, 1)
        assert list(odo.q) == pytest.approx(list(samples["vehicle_attitude"].q))
        assert odo.angular_velocity[0] == pytest.approx(core.attitude.p, abs=1e-6)  # roll: FRD x
        if bridged:
            assert list(samples["vehicle_angular_velocity"].xyz) == list(odo.angular_velocity)


def test_face_keeps_the_newest_visual_odometry_and_the_truth_log_records_it(tmp_path):
    from sitl.px4.commander import Commander
    from sitl.truth_log import TruthLog, read_truth_log

    face = DdsFace(Commander(load_vehicle("paper")), "1.15")
    assert face.visual_odometry is None
    msg = face.new("vehicle_visual_odometry", timestamp_sample=1_500_000, pose_frame=1,
                   position=[0.5, -0.25, -1.0], q=[math.nan] * 4, reset_counter=2,
                   quality=100)  # fmt: skip
    assert face.handle("vehicle_visual_odometry", msg) == []
    vo = face.visual_odometry
    assert face.counters.visual_odometry == 1
    assert (vo.timestamp_sample, vo.position, vo.reset_counter) == (
        1_500_000,
        (0.5, -0.25, -1.0),
        2,
    )
    assert vo.no_orientation and vo.pose_frame == 1 and vo.quality == 100
    log = TruthLog(tmp_path / "truth.jsonl")
    log.visual_odometry(1.52, vo)
    log.close()
    (event,) = read_truth_log(tmp_path / "truth.jsonl").events
    assert event["event"] == "visual_odometry" and event["t"] == 1.52
    assert event["t_sample"] == pytest.approx(1.5)
    assert event["p"] == [0.5, 0.25, 1.0]  # NED -> world north, west, up


def test_the_truth_log_keeps_every_period_while_the_server_catches_up(tmp_path, domain_id):
    """After a stall the server integrates seconds at once: the truth log still has a record
    every 10 ms of simulated time, and each STATUSTEXT at its own time."""
    from sitl.truth_log import read_truth_log

    path = tmp_path / "truth.jsonl"
    server = DdsServer(DdsServerConfig(domain_id=domain_id, mocap_target=None, quiet=True,
                                       truth_log=str(path)))  # fmt: skip
    try:
        server._advance(0.0, force_state=True)
        server._advance(3.5)  # 3.5 s of simulated time in one catch-up
    finally:
        server.close()
    ts = [r["t"] for r in read_truth_log(path).records]
    assert len(ts) == 351 and ts[0] == 0.0 and ts[-1] == pytest.approx(3.5)
    assert all(b - a == pytest.approx(0.01, abs=1e-6) for a, b in zip(ts, ts[1:], strict=False))
