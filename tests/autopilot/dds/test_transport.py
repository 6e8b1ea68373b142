"""The DDS transport: what one poll returns, waking, writing, and closing."""

from __future__ import annotations

import math
import os
import select
import time

import pytest

from companion.autopilot.dds import topics
from companion.autopilot.dds.cyclone_config import loopback_config
from companion.autopilot.dds.transport import DdsTransport, open_domain
from companion.autopilot.interface import DDS_RELEASES

WAIT_S = 10.0


def px4_side(version: str, domain_id: int) -> DdsTransport:
    """A stand-in for PX4's bridge: writes what the companion reads, reads what it writes."""
    return DdsTransport(
        version,
        domain_id=domain_id,
        inputs=topics.OUTPUTS,
        outputs=topics.INPUTS,
        reader_qos=topics.QosProfile(
            topics.Reliability.BEST_EFFORT, topics.Durability.VOLATILE, 64
        ),
        writer_qos=topics.PX4_WRITER,
    )


def wait_matched(transport: DdsTransport, topic: str) -> None:
    deadline = time.monotonic() + WAIT_S
    while transport.matched(topic) == 0:
        assert time.monotonic() < deadline, f"{topic} never matched"
        time.sleep(0.01)


_HELD: dict[tuple[int, str], list] = {}


def poll_until(transport: DdsTransport, topic: str, count: int) -> list:
    """``count`` samples of ``topic``; what polls bring for other topics is kept for later."""
    deadline = time.monotonic() + WAIT_S
    while time.monotonic() < deadline:
        for name, samples in transport.poll().items():
            _HELD.setdefault((id(transport), name), []).extend(samples)
        held = _HELD.get((id(transport), topic), [])
        if len(held) >= count:
            break
        time.sleep(0.01)
    return _HELD.pop((id(transport), topic), [])


@pytest.fixture(params=DDS_RELEASES)
def pair(request, domain_id):
    _HELD.clear()
    px4 = px4_side(request.param, domain_id)
    companion = DdsTransport(request.param, domain_id=domain_id, wake_fd=True)
    yield px4, companion
    companion.close()
    px4.close()


def test_poll_takes_every_pending_sample_once_in_order(pair):
    px4, companion = pair
    wait_matched(companion, "vehicle_attitude")
    before = time.monotonic()
    count = topics.READER.depth  # as many as one reader holds between two polls
    for stamp in range(1, count + 1):
        px4.write("vehicle_attitude", px4.new("vehicle_attitude", timestamp=stamp))
    px4.write("vehicle_status", px4.new("vehicle_status", nav_state=14, arming_state=2))
    deadline = time.monotonic() + WAIT_S
    got: dict[str, list] = {name: [] for name in companion.readers}
    while (len(got["vehicle_attitude"]) < count or not got["vehicle_status"]) and (
        time.monotonic() < deadline
    ):
        time.sleep(0.05)  # let samples pile up between polls, as between loop passes
        for name, samples in companion.poll().items():
            got[name] += samples
    assert [r.data.timestamp for r in got["vehicle_attitude"]] == list(range(1, count + 1))
    assert got["vehicle_status"][0].data.nav_state == 14
    assert set(companion.poll()) == set(companion.readers)
    assert all(samples == [] for samples in companion.poll().values())
    for r in got["vehicle_attitude"]:
        assert before - 1.0 <= r.arrived_at <= r.taken_at
        assert r.source_time_ns > 0


def test_reader_depth_bounds_what_waits_between_polls(domain_id):
    shallow = topics.QosProfile(topics.Reliability.BEST_EFFORT, topics.Durability.VOLATILE, 4)
    px4 = px4_side("1.16", domain_id)
    with DdsTransport("1.16", domain_id=domain_id, reader_qos=shallow) as companion:
        wait_matched(companion, "vehicle_attitude")
        for stamp in range(1, 11):
            px4.write("vehicle_attitude", px4.new("vehicle_attitude", timestamp=stamp))
        time.sleep(0.5)
        got = poll_until(companion, "vehicle_attitude", 4)
        assert [r.data.timestamp for r in got] == [7, 8, 9, 10]  # KEEP_LAST: the newest stay
    px4.close()


def test_the_wake_fd_is_readable_after_data_and_drained_by_poll(pair):
    px4, companion = pair
    wait_matched(companion, "vehicle_command_ack")
    companion.poll()
    assert select.select([companion.fileno()], [], [], 0)[0] == []
    px4.write("vehicle_command_ack", px4.new("vehicle_command_ack", command=176, result=0))
    assert select.select([companion.fileno()], [], [], WAIT_S)[0] == [companion.fileno()]
    got = companion.poll()["vehicle_command_ack"]
    assert [(r.data.command, r.data.result) for r in got] == [(176, 0)]
    assert select.select([companion.fileno()], [], [], 0)[0] == []


def test_only_the_wake_on_readers_end_the_wait_or_make_the_wake_fd_readable(domain_id):
    px4 = px4_side("1.16", domain_id)
    with DdsTransport("1.16", domain_id=domain_id, wake_fd=True,
                      wake_on=("vehicle_attitude",)) as companion:  # fmt: skip
        wait_matched(companion, "vehicle_attitude")
        wait_matched(companion, "vehicle_angular_velocity")
        companion.poll()
        px4.write("vehicle_angular_velocity", px4.new("vehicle_angular_velocity", xyz=[0.1, 0, 0]))
        rates = companion.readers["vehicle_angular_velocity"]
        deadline = time.monotonic() + WAIT_S
        while not rates.read() and time.monotonic() < deadline:  # arrived (left in the reader)
            time.sleep(0.01)
        assert not companion.wait(0.2)  # ... and ended no wait
        assert select.select([companion.fileno()], [], [], 0)[0] == []  # ... nor woke the pipe
        px4.write("vehicle_attitude", px4.new("vehicle_attitude", timestamp=7))
        assert companion.wait(WAIT_S)
        assert select.select([companion.fileno()], [], [], WAIT_S)[0] == [companion.fileno()]
        got = companion.poll()
        assert [r.data.timestamp for r in got["vehicle_attitude"]] == [7]
        assert len(got["vehicle_angular_velocity"]) == 1  # read with it
    px4.close()
    with pytest.raises(ValueError, match="vehicle_odometry"):
        DdsTransport("1.16", domain_id=domain_id, inputs=(topics.VEHICLE_ATTITUDE,),
                     wake_fd=True, wake_on=("vehicle_odometry",))  # fmt: skip


def test_wait_returns_on_data_or_timeout(pair):
    px4, companion = pair
    wait_matched(companion, "vehicle_angular_velocity")
    companion.poll()
    start = time.monotonic()
    assert companion.wait(0.05) is False
    assert time.monotonic() - start >= 0.04
    px4.write("vehicle_angular_velocity", px4.new("vehicle_angular_velocity", xyz=[0.1, 0, 0]))
    assert companion.wait(WAIT_S) is True
    assert companion.poll()["vehicle_angular_velocity"][0].data.xyz[0] == pytest.approx(0.1)


def test_writes_reach_px4s_readers_with_their_values(pair):
    px4, companion = pair
    wait_matched(px4, "actuator_motors")
    control = [0.25, 0.5, 0.75, 1.0] + [math.nan] * 8
    companion.write(
        "actuator_motors", companion.new("actuator_motors", timestamp=9, control=control)
    )
    companion.write(
        "offboard_control_mode", companion.new("offboard_control_mode", direct_actuator=True)
    )
    motors = poll_until(px4, "actuator_motors", 1)
    assert motors[0].data.control[:4] == [0.25, 0.5, 0.75, 1.0]
    assert all(math.isnan(c) for c in motors[0].data.control[4:])
    assert poll_until(px4, "offboard_control_mode", 1)[0].data.direct_actuator is True


def test_write_refuses_the_wrong_type_or_topic(pair):
    _, companion = pair
    with pytest.raises(TypeError, match="actuator_motors takes ActuatorMotors_"):
        companion.write("actuator_motors", companion.new("offboard_control_mode"))
    with pytest.raises(KeyError, match="vehicle_attitude is not an output"):
        companion.write("vehicle_attitude", companion.new("vehicle_attitude"))
    with pytest.raises(KeyError, match="nothing is not a topic"):
        companion.matched("nothing")


def test_versions_do_not_mix(domain_id):
    other = domain_id % 231 + 1
    px4 = px4_side("1.15", other)
    with DdsTransport("1.16", domain_id=other) as companion:
        assert companion.topic_names["vehicle_status"] == "rt/fmu/out/vehicle_status_v1"
        px4.write("vehicle_status", px4.new("vehicle_status", nav_state=14))
        time.sleep(0.5)
        assert companion.poll()["vehicle_status"] == []
        assert companion.matched("vehicle_status") == 0
        wait_matched(companion, "vehicle_attitude")  # unversioned topics still meet
    px4.close()


def test_a_sample_that_fails_to_decode_is_counted_and_dropped(pair):
    px4, companion = pair

    class Undecodable:
        def take(self, N):
            raise ValueError("cannot decode")

    companion.readers["actuator_outputs"] = Undecodable()
    wait_matched(companion, "vehicle_attitude")
    px4.write("vehicle_attitude", px4.new("vehicle_attitude", timestamp=5))
    got = poll_until(companion, "vehicle_attitude", 1)
    assert [r.data.timestamp for r in got] == [5]
    assert companion.dropped["actuator_outputs"] >= 1
    assert companion.dropped["vehicle_attitude"] == 0
    companion.readers.pop("actuator_outputs")


def test_close_is_idempotent_and_frees_the_participant(domain_id):
    domain = open_domain(domain_id, loopback_config(domain_id))
    before = len(domain.get_participants())
    transport = DdsTransport("1.16", domain_id=domain_id, wake_fd=True)
    assert len(domain.get_participants()) == before + 1
    fd = transport.fileno()
    transport.close()
    transport.close()
    assert len(domain.get_participants()) == before
    with pytest.raises(OSError):
        os.fstat(fd)
    assert transport.readers == {}
    with pytest.raises(RuntimeError, match="wake_fd"):
        transport.fileno()


def test_a_domain_keeps_its_first_configuration(domain_id):
    open_domain(domain_id, loopback_config(domain_id))
    with pytest.raises(RuntimeError, match="another configuration"):
        open_domain(domain_id, loopback_config(domain_id, max_participants=5))


def test_a_dropped_input_is_read_no_more_and_unmatched(pair):
    px4, companion = pair
    wait_matched(px4, "vehicle_status")
    companion.drop_input("vehicle_status")
    companion.drop_input("vehicle_status")  # once is enough
    deadline = time.monotonic() + WAIT_S
    while px4.matched("vehicle_status") and time.monotonic() < deadline:
        time.sleep(0.01)
    assert px4.matched("vehicle_status") == 0  # the writer sends it here no more
    px4.write("vehicle_status", px4.new("vehicle_status", nav_state=14))
    px4.write("vehicle_attitude", px4.new("vehicle_attitude", timestamp=3))
    got = poll_until(companion, "vehicle_attitude", 1)
    assert [r.data.timestamp for r in got] == [3]
    assert "vehicle_status" not in companion.poll()
