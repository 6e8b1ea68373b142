"""The .msg reader and the generated types: constants, versions, errors."""

from __future__ import annotations

import pytest

from companion.autopilot.dds import messages
from companion.autopilot.interface import DDS_RELEASES
from companion.core.errors import ConfigError

NEEDED = {
    "ActuatorMotors",
    "ActuatorOutputs",
    "OffboardControlMode",
    "VehicleAngularVelocity",
    "VehicleAttitude",
    "VehicleCommand",
    "VehicleCommandAck",
    "VehicleOdometry",
    "VehicleStatus",
}


def test_every_release_ships_every_needed_message():
    # the backend's list of releases is the shipped folders of definitions, no more, no less
    assert messages.supported_releases() == DDS_RELEASES == ("1.15", "1.16", "1.17")
    for release in messages.supported_releases():
        assert set(messages.definitions(release)) >= NEEDED


def test_constants_are_class_attributes_not_fields():
    cls = messages.idl_type("1.15", "VehicleStatus")
    assert cls.NAVIGATION_STATE_OFFBOARD == 14
    assert cls.ARMING_STATE_ARMED == 2
    assert cls.CONSTANTS["ARMING_STATE_DISARMED"] == 1
    assert "NAVIGATION_STATE_OFFBOARD" not in cls.__dataclass_fields__
    command = messages.idl_type("1.16", "VehicleCommand")
    assert command.VEHICLE_CMD_DO_SET_MODE == 176
    assert command.VEHICLE_CMD_COMPONENT_ARM_DISARM == 400
    assert messages.idl_type("1.16", "VehicleCommandAck").VEHICLE_CMD_RESULT_ACCEPTED == 0


def test_message_versions_of_v1_16():
    versions = {name: spec.message_version for name, spec in messages.definitions("1.16").items()}
    assert versions["VehicleStatus"] == 1
    assert versions["VehicleAttitude"] == 0
    assert versions["ActuatorMotors"] == 0
    assert all(spec.message_version == 0 for spec in messages.definitions("1.15").values())


def test_v1_17_changes_constants_two_versions_and_one_layout():
    """v1.17 against v1.16 (px4_msgs tags v1.16.2 and v1.17.0): VehicleLocalPosition goes to
    ``MESSAGE_VERSION`` 1 with its fields kept, BatteryStatus to 1 with fields removed and
    moved (its topic is ``battery_status_v1``), VehicleStatus and VehicleCommand gain or rename
    constants; no field of any other shipped message moves."""
    for name, spec in messages.definitions("1.17").items():
        if name != "BatteryStatus":
            assert spec.fields == messages.definition("1.16", name).fields, name
    assert messages.definition("1.17", "VehicleLocalPosition").message_version == 1
    battery = messages.definition("1.17", "BatteryStatus")
    assert battery.message_version == 1
    assert battery.fields != messages.definition("1.16", "BatteryStatus").fields
    status = messages.idl_type("1.17", "VehicleStatus")
    assert status.NAVIGATION_STATE_ALTITUDE_CRUISE == 8 and status.VEHICLE_TYPE_UNSPECIFIED == 0
    assert not hasattr(status, "NAVIGATION_STATE_FREE4")
    assert status.NAVIGATION_STATE_OFFBOARD == 14
    command = messages.idl_type("1.17", "VehicleCommand")
    assert command.VEHICLE_CMD_EXTERNAL_ATTITUDE_ESTIMATE == 620


def test_vehicle_status_differs_between_releases():
    v15 = [f.name for f in messages.definition("1.15", "VehicleStatus").fields]
    v16 = [f.name for f in messages.definition("1.16", "VehicleStatus").fields]
    assert "avoidance_system_valid" in v15
    assert "avoidance_system_valid" not in v16
    a = messages.idl_type("1.15", "VehicleStatus")
    b = messages.idl_type("1.16", "VehicleStatus")
    assert a is not b
    assert a.__idl__.idl_transformed_typename == b.__idl__.idl_transformed_typename
    assert a.__idl__.idl_transformed_typename == "px4_msgs::msg::dds_::VehicleStatus_"


def test_types_are_generated_once():
    assert messages.idl_type("1.16", "ActuatorMotors") is messages.idl_type(
        "v1.16", "ActuatorMotors"
    )


def test_fields_default_to_zero():
    sample = messages.idl_type("1.16", "ActuatorMotors")()
    assert sample.control == [0.0] * 12
    assert sample.timestamp == 0
    assert messages.idl_type("1.15", "OffboardControlMode")().direct_actuator is False


def test_a_value_that_does_not_fit_its_type_is_refused():
    cls = messages.idl_type("1.16", "ActuatorMotors")
    with pytest.raises(Exception, match="reversible_flags"):
        cls(reversible_flags=70000).serialize()
    with pytest.raises(Exception, match="control"):
        cls(control=[0.0] * 11).serialize()


@pytest.mark.parametrize("version", ["1.15", "v1.16", "1.16.1"])
def test_release_of_a_version(version):
    assert messages.px4_release(version) == version.lstrip("v")[:4]


@pytest.mark.parametrize("version", ["1.13", "1.18", "2.0"])
def test_versions_without_definitions_name_the_key(version):
    with pytest.raises(ConfigError, match="supported: 1.15, 1.16") as info:
        messages.px4_release(version)
    assert info.value.field == "autopilot.px4_version"


@pytest.mark.parametrize("version", ["", "one.fifteen", "1", "1.16-beta"])
def test_a_malformed_version_names_the_key(version):
    with pytest.raises(ConfigError, match="not a PX4 version") as info:
        messages.version_tuple(version)
    assert info.value.field == "autopilot.px4_version"


def test_parse_reads_fields_arrays_constants_and_comments():
    spec = messages.parse_msg(
        "Demo",
        "# heading\nuint64 timestamp # us\nfloat32[3] xyz\nuint8 MODE_A = 3\n"
        "int8 OFFSET=-2\nbool FLAG = true\n\nbool flag\nfloat64 K = 0.5\n"
        "uint32 MESSAGE_VERSION = 2\n",
    )
    assert [(f.name, f.type, f.length) for f in spec.fields] == [
        ("timestamp", "uint64", None),
        ("xyz", "float32", 3),
        ("flag", "bool", None),
    ]
    assert spec.constant("MODE_A") == 3
    assert spec.constant("OFFSET") == -2
    assert spec.constant("FLAG") is True
    assert spec.constant("K") == 0.5
    assert spec.message_version == 2
    with pytest.raises(KeyError, match="Demo has no constant NOPE"):
        spec.constant("NOPE")


@pytest.mark.parametrize(
    ("text", "reason"),
    [
        ("uint64 timestamp\nthis is not a field line\n", "demo.msg:2: cannot read"),
        ("uint64 timestamp\nuint8 timestamp\n", "demo.msg:2: timestamp is defined twice"),
        ("uint8 X = 300\nuint8 a\n", "demo.msg:1: 300 does not fit uint8"),
        ("uint8 X = 1.5\nuint8 a\n", "not an integer"),
        ("bool X = maybe\nuint8 a\n", "bool constant"),
        ("string name\n", "unsupported field type 'string'"),
        ("float32[0] a\n", "length 0"),
        ("uint8 X = 1\n", "has no fields"),
        ("float32 a\nfloat32 NAN_K = nan\n", "not finite"),
    ],
)
def test_bad_definitions_name_file_and_line(text, reason):
    with pytest.raises(messages.MsgDefinitionError, match=reason):
        messages.parse_msg("Demo", text, "demo.msg")


def test_nested_message_types_resolve_within_the_release(tmp_path, monkeypatch):
    folder = tmp_path / "v1.15"
    folder.mkdir()
    (folder / "Inner.msg").write_text("uint16 a\nfloat64 b\n")
    (folder / "Outer.msg").write_text("uint8 head\nInner one\nInner[2] two\n")
    monkeypatch.setattr(messages, "MSG_DIR", tmp_path)
    messages.clear_caches()
    try:
        outer = messages.idl_type("1.15", "Outer")
        inner = messages.idl_type("1.15", "Inner")
        sample = outer(head=1, one=inner(a=2, b=3.0), two=[inner(a=4), inner(b=5.0)])
        data = sample.serialize()
        # head at 0, one.a at 2, one.b at 8, two[0] at 16, two[1] at 32: 48 bytes in XCDR1.
        assert len(data) == 4 + 48
        assert outer.deserialize(data) == sample
    finally:
        monkeypatch.undo()
        messages.clear_caches()
