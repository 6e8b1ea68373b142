"""Topic names per PX4 version and namespace, and the QoS profiles."""

from __future__ import annotations

import pytest
from cyclonedds.qos import Policy

from companion.autopilot.dds import messages, topics
from companion.autopilot.dds.topics import Direction
from companion.core.errors import ConfigError


def names(version: str, namespace: str | None = None) -> dict[str, str]:
    return {
        spec.name: topics.topic_name(spec, version, namespace)
        for spec in topics.INPUTS + topics.OUTPUTS
    }


def test_v1_15_names_carry_no_version():
    assert names("1.15") == {
        "vehicle_attitude": "rt/fmu/out/vehicle_attitude",
        "vehicle_angular_velocity": "rt/fmu/out/vehicle_angular_velocity",
        "vehicle_status": "rt/fmu/out/vehicle_status",
        "vehicle_command_ack": "rt/fmu/out/vehicle_command_ack",
        "actuator_outputs": "rt/fmu/out/actuator_outputs",
        "battery_status": "rt/fmu/out/battery_status",
        "actuator_motors": "rt/fmu/in/actuator_motors",
        "offboard_control_mode": "rt/fmu/in/offboard_control_mode",
        "vehicle_command": "rt/fmu/in/vehicle_command",
        "vehicle_visual_odometry": "rt/fmu/in/vehicle_visual_odometry",
    }


def test_v1_16_suffixes_only_versioned_messages():
    got = names("1.16")
    assert got["vehicle_status"] == "rt/fmu/out/vehicle_status_v1"
    assert got["vehicle_attitude"] == "rt/fmu/out/vehicle_attitude"
    assert got["actuator_motors"] == "rt/fmu/in/actuator_motors"
    changed = {k for k in got if got[k] != names("1.15")[k]}
    assert changed == {"vehicle_status"}


def test_v1_17_names_every_topic_used_as_v1_16_does_but_battery_status():
    for ns in (None, "uav_1"):
        v16, v17 = names("1.16", ns), names("1.17", ns)
        assert v17.pop("battery_status") == v16.pop("battery_status") + "_v1"
        assert v17 == v16


def test_v1_17_suffixes_vehicle_local_position_from_its_definition():
    """The suffix comes from each release's own definition: VehicleLocalPosition has
    ``MESSAGE_VERSION`` 1 in v1.17, 0 in v1.16."""
    for px4, suffix in (("1.16", ""), ("1.17", "_v1")):
        version = messages.definition(px4, "VehicleLocalPosition").message_version
        name = topics.dds_topic_name(Direction.OUT, "vehicle_local_position", version, px4)
        assert name == f"rt/fmu/out/vehicle_local_position{suffix}"


def test_vehicle_odometry_is_read_from_fmu_out():
    assert topics.topic_name(topics.VEHICLE_ODOMETRY, "1.16") == "rt/fmu/out/vehicle_odometry"
    assert topics.VEHICLE_ODOMETRY not in topics.INPUTS


def test_namespace_goes_between_rt_and_fmu():
    got = names("1.16", "/uav_1/")
    assert got["vehicle_status"] == "rt/uav_1/fmu/out/vehicle_status_v1"
    assert got["actuator_motors"] == "rt/uav_1/fmu/in/actuator_motors"
    assert topics.topic_name(topics.ACTUATOR_MOTORS, "1.15", "fleet/a") == (
        "rt/fleet/a/fmu/in/actuator_motors"
    )
    assert names("1.15", "") == names("1.15")


@pytest.mark.parametrize(
    ("px4", "version", "expected"),
    [
        ("1.15", 3, "rt/fmu/out/x"),
        ("1.16", 0, "rt/fmu/out/x"),
        ("1.16", 3, "rt/fmu/out/x_v3"),
        ("1.18.1", 4, "rt/fmu/out/x_v4"),
        ("2.0", 1, "rt/fmu/out/x_v1"),
    ],
)
def test_suffix_rule_follows_the_configured_version(px4, version, expected):
    assert topics.dds_topic_name(Direction.OUT, "x", version, px4) == expected


@pytest.mark.parametrize("namespace", ["1uav", "uav-1", "a//b", "uav 1", "ü"])
def test_a_malformed_namespace_names_the_key(namespace):
    with pytest.raises(ConfigError, match="not a DDS namespace") as info:
        topics.check_namespace(namespace)
    assert info.value.field == "autopilot.namespace"


def test_negative_message_version_is_refused():
    with pytest.raises(ValueError, match="negative"):
        topics.dds_topic_name(Direction.IN, "x", -1, "1.16")


def test_profiles_match_what_px4_uses():
    assert topics.PX4_WRITER.reliability is topics.Reliability.BEST_EFFORT
    assert topics.PX4_WRITER.durability is topics.Durability.TRANSIENT_LOCAL
    assert topics.PX4_READER.reliability is topics.Reliability.BEST_EFFORT
    assert topics.PX4_READER.durability is topics.Durability.VOLATILE
    assert topics.READER.reliability is topics.Reliability.BEST_EFFORT
    assert topics.READER.durability is topics.Durability.VOLATILE
    assert topics.WRITER.reliability is topics.Reliability.BEST_EFFORT
    with pytest.raises(ValueError, match="depth"):
        topics.QosProfile(topics.Reliability.RELIABLE, topics.Durability.VOLATILE, 0)


def test_cyclone_qos_carries_each_policy_and_xcdr1():
    qos = topics.cyclone_qos(topics.PX4_WRITER)
    assert qos[Policy.Reliability] == Policy.Reliability.BestEffort
    assert qos[Policy.Durability] == Policy.Durability.TransientLocal
    assert qos[Policy.History] == Policy.History.KeepLast(1)
    assert qos[Policy.DataRepresentation] == Policy.DataRepresentation(
        use_cdrv0_representation=True
    )
    reliable = topics.cyclone_qos(
        topics.QosProfile(topics.Reliability.RELIABLE, topics.Durability.VOLATILE, 5)
    )
    assert isinstance(reliable[Policy.Reliability], Policy.Reliability.Reliable)
    assert reliable[Policy.History] == Policy.History.KeepLast(5)
