# BatteryStatus, PX4 v1.16: mirrors uORB msg/BatteryStatus.msg of PX4 v1.16.2
# (px4_msgs tag v1.16.2). Field names, types, array sizes, order and
# constants follow that definition; the comments are this project's.
# The battery as PX4 judges it: warning (NONE 0, LOW 1, CRITICAL 2, EMERGENCY 3, FAILED 4)
# from BAT_LOW_THR, BAT_CRIT_THR, BAT_EMERGEN_THR; remaining 0..1 (-1 unknown); voltage_v.
# uORB topics of this type: battery_status

uint32 MESSAGE_VERSION = 0
uint64 timestamp
bool connected
float32 voltage_v
float32 current_a
float32 current_average_a
float32 discharged_mah
float32 remaining
float32 scale
float32 time_remaining_s
float32 temperature
uint8 cell_count
uint8 SOURCE_POWER_MODULE = 0
uint8 SOURCE_EXTERNAL = 1
uint8 SOURCE_ESCS = 2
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
uint8 WARNING_NONE = 0
uint8 WARNING_LOW = 1
uint8 WARNING_CRITICAL = 2
uint8 WARNING_EMERGENCY = 3
uint8 WARNING_FAILED = 4
uint8 STATE_UNHEALTHY = 6
uint8 STATE_CHARGING = 7
uint8 FAULT_DEEP_DISCHARGE = 0
uint8 FAULT_SPIKES = 1
uint8 FAULT_CELL_FAIL= 2
uint8 FAULT_OVER_CURRENT = 3
uint8 FAULT_OVER_TEMPERATURE = 4
uint8 FAULT_UNDER_TEMPERATURE = 5
uint8 FAULT_INCOMPATIBLE_VOLTAGE = 6
uint8 FAULT_INCOMPATIBLE_FIRMWARE = 7
uint8 FAULT_INCOMPATIBLE_MODEL = 8
uint8 FAULT_HARDWARE_FAILURE = 9
uint8 FAULT_FAILED_TO_ARM = 10
uint8 FAULT_COUNT = 11
uint16 faults
uint8 warning
uint8 MAX_INSTANCES = 4
float32 full_charge_capacity_wh
float32 remaining_capacity_wh
uint16 over_discharge_count
float32 nominal_voltage
float32 internal_resistance_estimate
float32 ocv_estimate
float32 ocv_estimate_filtered
float32 volt_based_soc_estimate
float32 voltage_prediction
float32 prediction_error
float32 estimation_covariance_norm
