# OffboardControlMode, PX4 v1.17: mirrors uORB msg/OffboardControlMode.msg of PX4 v1.17.0
# (px4_msgs tag v1.17.0). Field names, types, array sizes, order and
# constants follow that definition; the comments are this project's.
# Offboard keep-alive: which setpoint kind the external controller provides.

uint64 timestamp
bool position
bool velocity
bool acceleration
bool attitude
bool body_rate
bool thrust_and_torque
bool direct_actuator
