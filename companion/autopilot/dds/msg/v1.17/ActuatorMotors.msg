# ActuatorMotors, PX4 v1.17: mirrors uORB msg/ActuatorMotors.msg of PX4 v1.17.0
# (px4_msgs tag v1.17.0). Field names, types, array sizes, order and
# constants follow that definition; the comments are this project's.
# Normalized per-motor commands; the companion writes it on fmu/in/actuator_motors.

uint32 MESSAGE_VERSION = 0
uint64 timestamp
uint64 timestamp_sample  # time of the data the command was computed from, us
uint16 reversible_flags  # bit i set: motor i is reversible
uint8 ACTUATOR_FUNCTION_MOTOR1 = 101
uint8 NUM_CONTROLS = 12
float32[12] control  # per motor: -1..1 (0..1 when not reversible); NaN stops the motor
