# VehicleAngularVelocity, PX4 v1.17: mirrors uORB msg/VehicleAngularVelocity.msg of PX4 v1.17.0
# (px4_msgs tag v1.17.0). Field names, types, array sizes, order and
# constants follow that definition; the comments are this project's.
# Body rates from the rate estimator, FRD body frame.
# uORB topics of this type: vehicle_angular_velocity vehicle_angular_velocity_groundtruth

uint32 MESSAGE_VERSION = 0
uint64 timestamp
uint64 timestamp_sample
float32[3] xyz  # rad/s about FRD body x, y, z
float32[3] xyz_derivative  # rad/s^2
