"""The pure PX4-like autopilot state machine (sitl.px4.autopilot): no sockets, time passed in."""

from __future__ import annotations

import math
import struct

import pytest

from companion.mavlink.env import mavlink as ml
from sitl.plant.vehicle import load_vehicle
from sitl.px4.autopilot import (
    ACTUATOR_OUTPUT_STATUS,
    ALL_LINKS,
    AUTOPILOT_VERSION,
    CAPABILITIES,
    MOCAP,
    PWM_MAX,
    PWM_MIN,
    PX4_SW_VERSION,
    SERVO_OUTPUT_RAW,
    Autopilot,
    AutopilotConfig,
    AutoSubMode,
    MainMode,
    command_from_pwm,
    decode_custom_mode,
    encode_custom_mode,
    geometry_params,
    is_lockstep_tick,
    pwm_us,
    scaled_sensors,
)

PERIOD = 0.02
_MAV = ml.MAVLink(None, 1, 191)


@pytest.fixture(scope="module")
def vehicle():
    return load_vehicle("paper")


def make(vehicle, **kw) -> Autopilot:
    cfg = AutopilotConfig(sensors=scaled_sensors(0.0), position_noise=0.0, velocity_noise=0.0)
    ap = Autopilot(vehicle, AutopilotConfig(**{**cfg.__dict__, **kw}))
    ap.add_link("offboard", "onboard")
    ap.advance_to(0.0)
    return ap


def _stamp(msg):
    msg.pack(_MAV)  # sets the header (source system / component) as a received message has
    return msg


def command(ap: Autopilot, cmd: int, *params: float, target: int = 1):
    p = [*params, *([0.0] * (7 - len(params)))]
    return ap.handle(_stamp(ml.MAVLink_command_long_message(target, 1, cmd, 0, *p)), "offboard")


def ack_result(replies) -> int:
    acks = [o.msg for o in replies if o.msg.get_type() == "COMMAND_ACK"]
    assert len(acks) == 1
    return acks[0].result


def actuator(ap: Autopilot, c, group: int = 0, target: int = 1):
    controls = [*c, *([0.0] * (8 - len(c)))]
    msg = ml.MAVLink_set_actuator_control_target_message(0, group, target, 1, controls)
    return ap.handle(_stamp(msg), "offboard")


def stream(ap: Autopilot, seconds: float, c=(0.0, 0.0, 0.0, 0.0)) -> list:
    out = []
    for _ in range(round(seconds / PERIOD)):
        actuator(ap, c)
        out += ap.advance_to(ap.t + PERIOD, sync_links=("offboard",))
    return out


def to_offboard_armed(ap: Autopilot) -> None:
    stream(ap, 1.0)
    assert ack_result(command(ap, ml.MAV_CMD_DO_SET_MODE, 1, 6)) == ml.MAV_RESULT_ACCEPTED
    assert ack_result(command(ap, ml.MAV_CMD_COMPONENT_ARM_DISARM, 1)) == ml.MAV_RESULT_ACCEPTED


def texts(out) -> list[str]:
    return [o.msg.text for o in out if o.msg.get_type() == "STATUSTEXT"]


def test_custom_mode_encoding():
    assert encode_custom_mode(MainMode.OFFBOARD) == 6 << 16
    assert encode_custom_mode(MainMode.AUTO, AutoSubMode.LAND) == (4 << 16) | (6 << 24)
    for main, sub in [(1, 0), (4, 3), (4, 6), (6, 0), (7, 0)]:
        assert decode_custom_mode(encode_custom_mode(main, sub)) == (main, sub)


def test_heartbeat_disarmed_then_armed(vehicle):
    ap = make(vehicle)
    hb = ap.heartbeat()
    assert hb.type == ml.MAV_TYPE_QUADROTOR
    assert hb.autopilot == ml.MAV_AUTOPILOT_PX4
    assert hb.base_mode == ml.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert decode_custom_mode(hb.custom_mode) == (MainMode.AUTO, AutoSubMode.LOITER)
    assert hb.system_status == ml.MAV_STATE_STANDBY
    to_offboard_armed(ap)
    hb = ap.heartbeat()
    assert hb.base_mode & ml.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.custom_mode == 6 << 16
    assert hb.system_status == ml.MAV_STATE_ACTIVE


def test_unknown_and_foreign_commands(vehicle):
    ap = make(vehicle)
    assert ack_result(command(ap, 31337)) == ml.MAV_RESULT_UNSUPPORTED
    assert command(ap, ml.MAV_CMD_COMPONENT_ARM_DISARM, 1, target=42) == []
    assert not ap.armed and ap.counters.other_target == 1
    assert ack_result(command(ap, ml.MAV_CMD_COMPONENT_ARM_DISARM, 7)) == ml.MAV_RESULT_DENIED


def test_offboard_needs_a_stream_of_about_a_second(vehicle):
    ap = make(vehicle)
    rejected = ml.MAV_RESULT_TEMPORARILY_REJECTED
    assert ack_result(command(ap, ml.MAV_CMD_DO_SET_MODE, 1, 6)) == rejected
    stream(ap, 0.5)
    assert ack_result(command(ap, ml.MAV_CMD_DO_SET_MODE, 1, 6)) == rejected
    ap.advance_to(ap.t + 0.6)  # the stream went stale
    stream(ap, 0.6)
    assert ack_result(command(ap, ml.MAV_CMD_DO_SET_MODE, 1, 6)) == rejected
    stream(ap, 0.4)
    assert ack_result(command(ap, ml.MAV_CMD_DO_SET_MODE, 1, 6)) == ml.MAV_RESULT_ACCEPTED
    assert ap.offboard
    # SET_MODE (the message) works too, and is acknowledged like DO_SET_MODE.
    msg = ml.MAVLink_set_mode_message(1, 1, encode_custom_mode(MainMode.AUTO, AutoSubMode.LAND))
    assert ack_result(ap.handle(_stamp(msg), "offboard")) == ml.MAV_RESULT_ACCEPTED
    assert (ap.main_mode, ap.sub_mode) == (4, 6)


def test_actuator_targets_drive_motors_only_in_offboard_armed(vehicle):
    ap = make(vehicle)
    stream(ap, 1.0, c=(0.3, 0.3, 0.3, 0.3))
    assert ap.motor_commands() == (0.0,) * 4
    assert ack_result(command(ap, ml.MAV_CMD_DO_SET_MODE, 1, 6)) == ml.MAV_RESULT_ACCEPTED
    assert ap.motor_commands() == (0.0,) * 4  # not armed
    assert ack_result(command(ap, ml.MAV_CMD_COMPONENT_ARM_DISARM, 1)) == ml.MAV_RESULT_ACCEPTED
    actuator(ap, (0.1, 0.2, 1.7, -0.5))
    assert ap.motor_commands() == (0.1, 0.2, 1.0, 0.0)  # clipped to [0, 1]
    actuator(ap, (0.1, math.nan, 0.1, 0.1))
    assert ap.counters.setpoints_nan == 1
    actuator(ap, (0.9, 0.9, 0.9, 0.9), group=1)
    actuator(ap, (0.9, 0.9, 0.9, 0.9), target=9)
    assert ap.motor_commands() == (0.1, 0.2, 1.0, 0.0)
    assert ap.counters.setpoints_other_group == 1


def test_arming_rules_in_the_air(vehicle):
    ap = make(vehicle)
    ap.plant.hover(1.0)
    rejected = ml.MAV_RESULT_TEMPORARILY_REJECTED
    assert ack_result(command(ap, ml.MAV_CMD_COMPONENT_ARM_DISARM, 1)) == rejected
    assert ack_result(command(ap, ml.MAV_CMD_COMPONENT_ARM_DISARM, 1, 21196)) == 0
    assert ap.armed
    assert ack_result(command(ap, ml.MAV_CMD_COMPONENT_ARM_DISARM, 0)) == rejected
    assert ap.armed
    assert ack_result(command(ap, ml.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196)) == 0
    assert not ap.armed


def test_hold_mode_keeps_the_vehicle_in_the_air(vehicle):
    ap = make(vehicle)
    ap.plant.hover(1.0)
    command(ap, ml.MAV_CMD_COMPONENT_ARM_DISARM, 1, 21196)
    ap.advance_to(3.0)
    assert ap.plant.position[2] == pytest.approx(1.0, abs=0.1)
    assert not ap.plant.on_ground


@pytest.mark.parametrize("action", ["land", "disarm"])
def test_offboard_loss_failsafe(vehicle, action):
    ap = make(vehicle, offboard_loss_action=action)
    to_offboard_armed(ap)
    hover = tuple(float(c) * 1.03 for c in vehicle.hover_command())
    stream(ap, 1.5, c=hover)
    assert not ap.plant.on_ground
    out = ap.advance_to(ap.t + 1.05)
    assert any("Failsafe" in t for t in texts(out))
    assert ap.heartbeat().system_status == ml.MAV_STATE_CRITICAL
    if action == "disarm":
        assert not ap.armed
        return
    assert decode_custom_mode(ap.heartbeat().custom_mode) == (MainMode.AUTO, AutoSubMode.LAND)
    out = ap.advance_to(ap.t + 8.0)
    assert ap.plant.on_ground and not ap.armed and not ap.plant.crashed
    assert ap.plant.max_touchdown_speed < 1.0
    assert ap.flights_completed == 1
    assert any("Disarmed" in t for t in texts(out))


def test_lockstep_order_and_stamps(vehicle):
    ap = make(vehicle)
    out = ap.advance_to(PERIOD, sync_links=("offboard",))
    kinds = [o.msg.get_type() for o in out]
    assert kinds[0] == "ATT_POS_MOCAP" and out[0].link == MOCAP
    assert kinds[-1] == "ATTITUDE" and out[-1].msg.time_boot_ms == 20
    first_att = kinds.index("ATTITUDE")
    assert all(k == "ATTITUDE" for k in kinds[first_att:])
    # The final ATTITUDE is there even when the peer switched the stream off.
    command(ap, ml.MAV_CMD_SET_MESSAGE_INTERVAL, ml.MAVLINK_MSG_ID_ATTITUDE, -1)
    out = ap.advance_to(2 * PERIOD, sync_links=("offboard",))
    assert out[-1].msg.get_type() == "ATTITUDE" and out[-1].msg.time_boot_ms == 40
    assert is_lockstep_tick(
        _stamp(ml.MAVLink_set_actuator_control_target_message(0, 0, 1, 1, [0] * 8))
    )


def count(out, kind: str) -> int:
    return sum(o.msg.get_type() == kind for o in out)


def test_set_message_interval(vehicle):
    ap = make(vehicle)
    assert count(ap.advance_to(1.0), "ATTITUDE") == 100
    r = command(ap, ml.MAV_CMD_SET_MESSAGE_INTERVAL, ml.MAVLINK_MSG_ID_ATTITUDE, 40000)
    assert ack_result(r) == ml.MAV_RESULT_ACCEPTED
    assert count(ap.advance_to(2.0), "ATTITUDE") == 25
    command(ap, ml.MAV_CMD_SET_MESSAGE_INTERVAL, ml.MAVLINK_MSG_ID_ATTITUDE, -1)
    assert count(ap.advance_to(3.0), "ATTITUDE") == 0
    command(ap, ml.MAV_CMD_SET_MESSAGE_INTERVAL, ml.MAVLINK_MSG_ID_ATTITUDE, 0)
    assert count(ap.advance_to(4.0), "ATTITUDE") == 100
    r = command(ap, ml.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 1000)
    assert ack_result(r) == ml.MAV_RESULT_DENIED


def test_autopilot_version_on_request(vehicle):
    ap = make(vehicle)
    for replies in (
        command(ap, ml.MAV_CMD_REQUEST_MESSAGE, AUTOPILOT_VERSION),
        command(ap, ml.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1),
    ):
        assert ack_result(replies) == ml.MAV_RESULT_ACCEPTED
        (v,) = [o.msg for o in replies if o.msg.get_type() == "AUTOPILOT_VERSION"]
        assert v.flight_sw_version == PX4_SW_VERSION == 0x010D03FF
        assert v.capabilities == CAPABILITIES
        assert v.capabilities & ml.MAV_PROTOCOL_CAPABILITY_MAVLINK2
        assert v.capabilities & 1024  # SET_ACTUATOR_TARGET
    replies = command(ap, ml.MAV_CMD_REQUEST_MESSAGE, ml.MAVLINK_MSG_ID_HOME_POSITION)
    assert [o.msg.get_type() for o in replies] == ["COMMAND_ACK", "HOME_POSITION"]


def test_frames_of_attitude_position_and_mocap(vehicle):
    ap = make(vehicle)
    ap.plant.set_state(position=(1.0, 2.0, 3.0), euler=(0.1, 0.2, 0.3))
    out = ap.advance_to(0.03)  # the sample of 20 ms (10 ms sensor grid, 4 ms latency)
    att = [o.msg for o in out if o.msg.get_type() == "ATTITUDE"][-1]
    assert (att.roll, att.pitch, att.yaw) == pytest.approx((0.1, -0.2, -0.3), abs=2e-3)
    (lpn,) = [o.msg for o in ap.advance_to(0.06) if o.msg.get_type() == "LOCAL_POSITION_NED"]
    fx, fy, fz = ap.plant.frame_position()
    assert (lpn.x, lpn.y, lpn.z) == pytest.approx((fx, -fy, -fz), abs=0.02)
    mocap = [o.msg for o in ap.advance_to(0.07) if o.link == MOCAP]
    assert mocap and (mocap[-1].x, mocap[-1].y, mocap[-1].z) == pytest.approx(
        (fx, -fy, -fz), abs=0.05
    )


def test_statustext_and_params(vehicle):
    ap = make(vehicle)
    msg = ml.MAVLink_param_set_message(1, 1, b"COM_OF_LOSS_T", 0.5, ml.MAV_PARAM_TYPE_REAL32)
    replies = ap.handle(_stamp(msg), "offboard")
    assert replies[0].msg.param_value == 0.5 and replies[0].link is ALL_LINKS
    assert ap.params["COM_OF_LOSS_T"] == 0.5
    to_offboard_armed(ap)
    out = ap.advance_to(ap.t + 0.6)
    assert any("Offboard control lost" in t for t in texts(out))


def param_set(ap: Autopilot, name: str, value: float) -> list:
    msg = ml.MAVLink_param_set_message(1, 1, name.encode(), value, ml.MAV_PARAM_TYPE_REAL32)
    return ap.handle(_stamp(msg), "offboard")


@pytest.mark.parametrize(
    "name,value",
    [("MPC_LAND_SPEED", -1.0), ("MPC_LAND_SPEED", 0.0), ("MPC_LAND_SPEED", 50.0),
     ("COM_OF_LOSS_T", -0.5), ("COM_OF_LOSS_T", 61.0), ("COM_OF_LOSS_T", math.nan),
     ("COM_DISARM_PRFLT", math.inf)],
)  # fmt: skip
def test_param_set_out_of_range_is_refused_with_the_unchanged_value(vehicle, name, value):
    ap = make(vehicle)
    before = ap.params[name]
    replies = param_set(ap, name, value)
    (pv,) = [o.msg for o in replies if o.msg.get_type() == "PARAM_VALUE"]
    assert pv.param_id == name and pv.param_value == before and ap.params[name] == before
    assert ap.counters.params_refused == 1
    assert any(t.startswith("Param refused") and name in t for t in texts(ap.advance_to(0.01)))


def test_param_set_in_range_is_taken_and_a_refused_land_speed_still_lands(vehicle):
    ap = make(vehicle)
    assert param_set(ap, "MPC_LAND_SPEED", 0.8)[0].msg.param_value == pytest.approx(0.8)
    assert ap.params["MPC_LAND_SPEED"] == pytest.approx(0.8)
    assert param_set(ap, "MPC_LAND_SPEED", -1.0)[0].msg.param_value == pytest.approx(0.8)
    assert param_set(ap, "NO_SUCH_PARAM", 1.0) == []  # as PX4: unknown names get no value
    ap.plant.set_state(position=(0.0, 0.0, 1.0))
    assert ack_result(command(ap, ml.MAV_CMD_COMPONENT_ARM_DISARM, 1, 21196)) == 0  # in the air
    assert ack_result(command(ap, ml.MAV_CMD_NAV_LAND)) == ml.MAV_RESULT_ACCEPTED
    ap.advance_to(ap.t + 0.5)
    z0 = ap.plant.frame_position()[2]
    ap.advance_to(ap.t + 0.5)
    assert ap.plant.frame_position()[2] < z0 - 0.2  # descending at ~0.8 m/s, not climbing


def test_armed_without_take_off_disarms_after_com_disarm_prflt(vehicle):
    ap = make(vehicle)
    assert ap.params["COM_DISARM_PRFLT"] == 10.0  # PX4's default
    to_offboard_armed(ap)
    out = stream(ap, 9.8)  # idle on the ground, in OFFBOARD
    assert ap.armed and not any("Disarmed" in t for t in texts(out))
    out = stream(ap, 0.4)
    assert not ap.armed and "Disarmed by auto preflight disarming" in texts(out)
    assert ap.flights_completed == 0
    # arming again restarts the timeout
    assert ack_result(command(ap, ml.MAV_CMD_COMPONENT_ARM_DISARM, 1)) == ml.MAV_RESULT_ACCEPTED
    stream(ap, 5.0)
    assert ap.armed


def test_com_disarm_prflt_off_and_not_after_a_take_off(vehicle):
    ap = make(vehicle, disarm_preflight=-1.0)
    to_offboard_armed(ap)
    stream(ap, 12.0)
    assert ap.armed  # <= 0: never
    ap = make(vehicle)
    to_offboard_armed(ap)
    stream(ap, 0.6, c=(0.9,) * 4)  # lifts off: a take-off was detected
    assert not ap.plant.on_ground
    assert ack_result(command(ap, ml.MAV_CMD_DO_SET_MODE, 1, 4, 6)) == 0  # AUTO.LAND
    for _ in range(12):  # down at MPC_LAND_SPEED, disarmed by the landing, not the timeout
        out = ap.advance_to(ap.t + 1.0)
        if not ap.armed:
            break
    assert not ap.armed and "Disarmed by landed" in texts(out) and ap.flights_completed == 1


def outputs(out, kind: str) -> list:
    return [o.msg for o in out if o.msg.get_type() == kind]


def test_pwm_mapping():
    assert pwm_us(0.0) == PWM_MIN == 1000 and pwm_us(1.0) == PWM_MAX == 2000
    assert pwm_us(0.25) == 1250 and pwm_us(-0.3) == 1000 and pwm_us(1.4) == 2000
    for c in (0.0, 0.123, 0.5, 1.0):
        assert command_from_pwm(pwm_us(c)) == pytest.approx(c)


def test_motor_outputs_decode_to_the_offboard_commands_applied(vehicle):
    ap = make(vehicle)
    to_offboard_armed(ap)
    command(ap, ml.MAV_CMD_SET_MESSAGE_INTERVAL, SERVO_OUTPUT_RAW, 20000)
    command(ap, ml.MAV_CMD_SET_MESSAGE_INTERVAL, ACTUATOR_OUTPUT_STATUS, 20000)
    c = (0.1, 0.25, 0.5, 0.8)
    out = stream(ap, 0.1, c=c)
    mav = ml.MAVLink(None, 1, 1)
    for kind in ("SERVO_OUTPUT_RAW", "ACTUATOR_OUTPUT_STATUS"):
        (last,) = outputs(out, kind)[-1:]
        decoded = mav.decode(bytearray(last.pack(ml.MAVLink(None, 1, 1))))  # over the wire
        if kind == "SERVO_OUTPUT_RAW":
            us = [decoded.servo1_raw, decoded.servo2_raw, decoded.servo3_raw, decoded.servo4_raw]
            assert (decoded.servo5_raw, decoded.servo16_raw) == (0, 0)  # unused outputs
            assert us == [1100, 1250, 1500, 1800]
        else:
            us = list(decoded.actuator[:4])
            assert decoded.active == 4 and decoded.actuator[4] == 0.0
        assert [command_from_pwm(x) for x in us] == pytest.approx(c, abs=1e-6)
        assert ap.core.applied == c


def test_motor_outputs_follow_the_autopilots_own_commands(vehicle):
    ap = make(vehicle)
    command(ap, ml.MAV_CMD_SET_MESSAGE_INTERVAL, ACTUATOR_OUTPUT_STATUS, 20000)
    (disarmed,) = outputs(ap.advance_to(ap.t + 0.02), "ACTUATOR_OUTPUT_STATUS")
    assert list(disarmed.actuator[:4]) == [PWM_MIN] * 4
    ap.plant.hover(1.0)
    command(ap, ml.MAV_CMD_COMPONENT_ARM_DISARM, 1, 21196)  # hold in AUTO.LOITER
    for _ in range(25):
        (msg,) = outputs(ap.advance_to(ap.t + 0.02), "ACTUATOR_OUTPUT_STATUS")
        applied = ap.core.applied
        assert [command_from_pwm(x) for x in msg.actuator[:4]] == pytest.approx(applied, abs=1e-5)
    # the hold controller's own commands: about the hover thrust, not idle, not the setpoint
    hover = vehicle.hover_command()
    assert [command_from_pwm(x) for x in msg.actuator[:4]] == pytest.approx(hover, abs=0.05)


def test_the_vehicles_layout_is_answered_as_px4_control_allocation_parameters():
    vehicle = load_vehicle("quad_x")
    ap = make(vehicle)
    read = ml.MAVLink_param_request_read_message(1, 1, b"CA_ROTOR_COUNT", -1)
    (pv,) = [o.msg for o in ap.handle(_stamp(read), "offboard")]
    assert pv.param_type == ml.MAV_PARAM_TYPE_INT32
    assert struct.unpack("<i", struct.pack("<f", pv.param_value))[0] == 4  # bytewise, as PX4
    params = geometry_params(vehicle)
    r = vehicle.positions_from_cm()
    for i in range(4):
        px, py, km = (params[f"CA_ROTOR{i}_{k}"][0] for k in ("PX", "PY", "KM"))
        assert (px, py) == pytest.approx((r[i][0], -r[i][1]))  # FLU -> FRD
        assert km == pytest.approx(
            (1 if vehicle.spins[i] == "ccw" else -1) * vehicle.b[i] / vehicle.k[i]
        )
    assert params["CA_ROTOR0_KM"][0] > 0 and params["CA_ROTOR2_KM"][0] < 0  # M1 CCW, M3 CW
    read = ml.MAVLink_param_request_read_message(1, 1, b"CA_ROTOR2_KM", -1)
    (pv,) = [o.msg for o in ap.handle(_stamp(read), "offboard")]
    assert pv.param_type == ml.MAV_PARAM_TYPE_REAL32
    assert pv.param_value == pytest.approx(params["CA_ROTOR2_KM"][0])


def test_inject_failure_over_mavlink_needs_sys_failure_en(vehicle):
    assert ack_result(command(make(vehicle), ml.MAV_CMD_INJECT_FAILURE, 101, 1, 1)) == (
        ml.MAV_RESULT_DENIED
    )
    ap = make(vehicle, failure_injection=True)
    assert ack_result(command(ap, ml.MAV_CMD_INJECT_FAILURE, 101, 1, 1)) == ml.MAV_RESULT_ACCEPTED
    assert ap.core.plant.params.k[0] < 1e-2 * vehicle.k[0]
    nan = float("nan")
    assert ack_result(command(ap, ml.MAV_CMD_INJECT_FAILURE, 101, 1, nan)) == ml.MAV_RESULT_DENIED
    assert ap.core.plant.params.k[1] == vehicle.k[1]  # NaN is no "every motor"
