# BatteryStatus, PX4 v1.15: mirrors uORB msg/BatteryStatus.msg of PX4 v1.15.4
# (px4_msgs tag v1.15.4). Field names, types, array sizes, order and
# constants follow that definition; the comments are this project's.
# The battery as PX4 judges it: warning (NONE 0, LOW 1, CRITICAL 2, EMERGENCY 3, FAILED 4)
# from BAT_LOW_THR, BAT_CRIT_THR, BAT_EMERGEN_THR; remaining 0..1 (-1 unknown); voltage_v.
# uORB topics of this type: battery_status

uint64 timestamp
bool connected
float32 voltage_v
float32 voltage_filtered_v
float32 current_a
float32 current_filtered_a
float32 current_average_a
float32 discharged_mah
float32 remaining
float32 scale
float32 time_remaining_s
float32 temperature
uint8 cell_count
uint8 BATTERY_SOURCE_POWER_MODULE = 0
uint8 BATTERY_SOURCE_EXTERNAL = 1
uint8 BATTERY_SOURCE_ESCS = 2
uint8 source
uint8 priority
uint16 capacity
uint16 cycle_count
uint16 average_time_to_empty
uint16 serial_number
uint16 manufacture_date
uint16 state_of_health
uint16 max_error
uint8 id
uint16 interface_error
float32[14] voltage_cell_v
float32 max_cell_voltage_delta
bool is_powering_off
bool is_required
uint8 BATTERY_WARNING_NONE = 0
uint8 BATTERY_WARNING_LOW = 1
uint8 BATTERY_WARNING_CRITICAL = 2
uint8 BATTERY_WARNING_EMERGENCY = 3
uint8 BATTERY_WARNING_FAILED = 4
uint8 BATTERY_STATE_UNHEALTHY = 6
uint8 BATTERY_STATE_CHARGING = 7
uint8 BATTERY_FAULT_DEEP_DISCHARGE = 0
uint8 BATTERY_FAULT_SPIKES = 1
uint8 BATTERY_FAULT_CELL_FAIL= 2
uint8 BATTERY_FAULT_OVER_CURRENT = 3
uint8 BATTERY_FAULT_OVER_TEMPERATURE = 4
uint8 BATTERY_FAULT_UNDER_TEMPERATURE = 5
uint8 BATTERY_FAULT_INCOMPATIBLE_VOLTAGE = 6
uint8 BATTERY_FAULT_INCOMPATIBLE_FIRMWARE = 7
uint8 BATTERY_FAULT_INCOMPATIBLE_MODEL = 8
uint8 BATTERY_FAULT_HARDWARE_FAILURE = 9
uint8 BATTERY_WARNING_OVER_TEMPERATURE = 10
uint8 BATTERY_FAULT_COUNT = 11
uint16 faults
uint32 custom_faults
uint8 warning
uint8 mode
uint8 BATTERY_MODE_UNKNOWN = 0
uint8 BATTERY_MODE_AUTO_DISCHARGING = 1
uint8 BATTERY_MODE_HOT_SWAP = 2
uint8 BATTERY_MODE_COUNT = 3
uint8 MAX_INSTANCES = 4
float32 average_power
float32 available_energy
float32 full_charge_capacity_wh
float32 remaining_capacity_wh
float32 design_capacity
uint16 average_time_to_full
uint16 over_discharge_count
float32 nominal_voltage
