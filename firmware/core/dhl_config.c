/* The robot config compiled into the firmware: every number comes from dhl_robot.h, which the
 * protocol schema's generator writes from configs/robots/<robot>.yaml (the YAML stays the one
 * source; the limits hash is computed there the same way as on the host). */
#include "dhl_config.h"

#include "board_impl.h" /* the board layer says which implementation this is */
#include "dhl_robot.h"

#define FW_MAJOR 0
#define FW_MINOR 3
#define FW_PATCH 0

_Static_assert(DHL_ROBOT_N_JOINTS <= DHL_MAX_JOINTS, "the robot's joints fit a JOINT_STATE");
_Static_assert(1000000u % DHL_ROBOT_SERVO_RATE_HZ == 0, "whole-microsecond servo period");
_Static_assert(DHL_ROBOT_STATE_RATE_HZ == 0 || 1000000u % DHL_ROBOT_STATE_RATE_HZ == 0, "whole-microsecond stream period");

#ifdef DHL_KEY_HEADER
#include DHL_KEY_HEADER /* make KEY=file: DHL_KEY_BYTES {..}, never committed */
static const uint8_t key[] = DHL_KEY_BYTES;
_Static_assert(sizeof key >= DHL_MIN_KEY_LEN && sizeof key <= DHL_MAX_KEY_LEN, "key length");
#define KEY_PTR key
#define KEY_LEN sizeof key
#else
#define KEY_PTR 0
#define KEY_LEN 0u
#endif

const dhl_config_t dhl_board_config = {
    .n_joints = DHL_ROBOT_N_JOINTS,
    .lower = DHL_ROBOT_LOWER,
    .upper = DHL_ROBOT_UPPER,
    .v_max = DHL_ROBOT_VELOCITY,
    .home = DHL_ROBOT_HOME,
    .range_tol = DHL_ROBOT_RANGE_TOLERANCE_RAD,
    .grip_max = DHL_ROBOT_GRIPPER_MAX_OPENING_M,
    .grip_speed = DHL_ROBOT_GRIPPER_SPEED_M_S,
    .grip_tol = DHL_ROBOT_GRIPPER_TOLERANCE_M,
    .limits_hash = DHL_ROBOT_LIMITS_HASH,
    .servo_rate_hz = DHL_ROBOT_SERVO_RATE_HZ,
    .state_rate_hz = DHL_ROBOT_STATE_RATE_HZ,
    .watchdog_ms = DHL_ROBOT_WATCHDOG_MS,
    .fw_version = {FW_MAJOR, FW_MINOR, FW_PATCH},
    .implementation = DHL_BOARD_IMPLEMENTATION,
    .control_period_us = (uint32_t)(1e6 / DHL_ROBOT_CONTROL_RATE_HZ + 0.5),
    .reach_m = DHL_ROBOT_REACH_M_F64,
    .key = KEY_PTR,
    .key_len = KEY_LEN,
};
