# ActuatorOutputs, PX4 v1.17: mirrors uORB msg/ActuatorOutputs.msg of PX4 v1.17.0
# (px4_msgs tag v1.17.0). Field names, types, array sizes, order and
# constants follow that definition; the comments are this project's.
# The values PX4 sends to its output drivers (read for a shadow mode).
# uORB topics of this type: actuator_outputs actuator_outputs_sim actuator_outputs_debug

uint64 timestamp
uint8 NUM_ACTUATOR_OUTPUTS = 16
uint8 NUM_ACTUATOR_OUTPUT_GROUPS = 4
uint32 noutputs
float32[16] output  # raw output values (PWM us, or the driver's unit)
