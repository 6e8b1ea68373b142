# TimesyncStatus, PX4 v1.17: mirrors uORB msg/TimesyncStatus.msg of PX4 v1.17.0
# (px4_msgs tag v1.17.0). Field names, types, array sizes, order and
# constants follow that definition; the comments are this project's.
# PX4's view of its clock offset to the bridge.

uint64 timestamp
uint8 SOURCE_PROTOCOL_UNKNOWN = 0
uint8 SOURCE_PROTOCOL_MAVLINK = 1
uint8 SOURCE_PROTOCOL_DDS = 2
uint8 source_protocol
uint64 remote_timestamp
int64 observed_offset
int64 estimated_offset
uint32 round_trip_time
