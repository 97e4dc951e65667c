/* Message types, codes and payload sizes of docs/protocol.md version 1.
 * STAND-IN until firmware/generated/dhl_protocol.h (generated from the protocol schema) lands;
 * then this file only maps the generated names, and no number is written here. */
#ifndef DHL_MSG_H
#define DHL_MSG_H

#define DHL_PROTOCOL_VERSION 1

#define DHL_MSG_HELLO 0x01
#define DHL_MSG_HEARTBEAT 0x02
#define DHL_MSG_ENABLE 0x03
#define DHL_MSG_DISABLE 0x04
#define DHL_MSG_ESTOP 0x05
#define DHL_MSG_CLEAR 0x06
#define DHL_MSG_GET_STATE 0x07
#define DHL_MSG_SET_JOINT_TARGETS 0x10
#define DHL_MSG_SET_GRIPPER 0x11
#define DHL_MSG_INFO 0x81
#define DHL_MSG_JOINT_STATE 0x82
#define DHL_MSG_ACK 0x83
#define DHL_MSG_NACK 0x84

#define DHL_LEN_HELLO 5
#define DHL_LEN_SET_GRIPPER 5
#define DHL_LEN_INFO 20
#define DHL_LEN_JOINT_STATE(n) (20 + 8 * (n))
#define DHL_LEN_SET_JOINT_TARGETS(n) (2 + 4 * (n))
#define DHL_LEN_ACK 4
#define DHL_LEN_NACK 6

#define DHL_ERR_BAD_LENGTH 1
#define DHL_ERR_UNKNOWN_TYPE 2
#define DHL_ERR_NOT_FINITE 3
#define DHL_ERR_OUT_OF_RANGE 4
#define DHL_ERR_NOT_ENABLED 5
#define DHL_ERR_FAULT_LATCHED 6
#define DHL_ERR_ESTOPPED 7
#define DHL_ERR_NOT_HANDSHAKEN 8
#define DHL_ERR_LIMITS_MISMATCH 9
#define DHL_ERR_VERSION_MISMATCH 10
#define DHL_ERR_WRONG_JOINT_COUNT 11
#define DHL_ERR_STALE_SEQ 12

#define DHL_FAULT_WATCHDOG 0x0001
#define DHL_FAULT_ESTOP 0x0002

#define DHL_STATUS_HANDSHAKEN 0x01
#define DHL_STATUS_MOVING 0x02
#define DHL_STATUS_GRIPPER_MOVING 0x04
#define DHL_STATUS_TARGET_CLAMPED 0x08

#define DHL_FLAG_ACK_REQUESTED 0x01

#endif
