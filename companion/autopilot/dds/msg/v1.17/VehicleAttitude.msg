# VehicleAttitude, PX4 v1.17: mirrors uORB msg/VehicleAttitude.msg of PX4 v1.17.0
# (px4_msgs tag v1.17.0). Field names, types, array sizes, order and
# constants follow that definition; the comments are this project's.
# Attitude estimate: quaternion (w, x, y, z) rotating FRD body into NED.
# uORB topics of this type: vehicle_attitude vehicle_attitude_groundtruth external_ins_attitude estimator_attitude

uint32 MESSAGE_VERSION = 0
uint64 timestamp
uint64 timestamp_sample
float32[4] q  # w, x, y, z; FRD body to NED world
float32[4] delta_q_reset
uint8 quat_reset_counter
