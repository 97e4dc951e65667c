/* The robot config compiled into the firmware: every number comes from dhl_robot.h, which the
 * protocol schema's generator writes from configs/robots/<robot>.yaml (the YAML stays the one
 * source; the limits hash is computed there the same way as on the host). */
#include "dhl_config.h"

#include "dhl_robot.h"

#define FW_MAJOR 0
#define FW_MINOR 2
#define FW_PATCH 0

_Static_assert(DHL_ROBOT_N_JOINTS <= DHL_MAX_JOINTS, "the robot's joints fit a JOINT_STATE");

const dhl_config_t dhl_board_config = {
    .n_joints = DHL_ROBOT_N_JOINTS,
    .lower = DHL_ROBOT_LOWER,
    .upper = DHL_ROBOT_UPPER,
    .v_max = DHL_ROBOT_VELOCITY,
    .home = DHL_ROBOT_HOME,
    .range_tol = DHL_ROBOT_RANGE_TOLERANCE,
    .grip_max = DHL_ROBOT_GRIPPER_MAX_OPENING,
    .grip_speed = DHL_ROBOT_GRIPPER_SPEED,
    .grip_tol = DHL_ROBOT_GRIPPER_TOLERANCE,
    .limits_hash = DHL_ROBOT_LIMITS_HASH,
    .servo_rate_hz = DHL_ROBOT_SERVO_RATE_HZ,
    .state_rate_hz = DHL_ROBOT_STATE_RATE_HZ,
    .watchdog_us = DHL_ROBOT_WATCHDOG_US,
    .fw_version = {FW_MAJOR, FW_MINOR, FW_PATCH},
};
