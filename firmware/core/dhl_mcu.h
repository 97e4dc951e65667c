/* The MCU firmware's portable core: the protocol's state machine (docs/protocol.md sections 5
 * and 6), the mirror of the executable specification dhlearn/mcu/firmware.py.
 *
 * No I/O and no clock: dhl_mcu_step() takes the received bytes and the time in microseconds,
 * and hands the frames to send to a callback. The same code runs on the board (board/) and in
 * the host build under the sanitizers (host/). No dynamic allocation: every buffer is a member. */
#ifndef DHL_MCU_H
#define DHL_MCU_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#include "dhl_actuator.h"
#include "dhl_frame.h"

#define DHL_MAX_JOINTS DHL_AXES_MAX

/* What the firmware enforces, from the robot config (board builds: the generated dhl_robot.h). */
typedef struct {
    uint8_t n_joints;
    float lower[DHL_MAX_JOINTS];  /* rad */
    float upper[DHL_MAX_JOINTS];  /* rad */
    float v_max[DHL_MAX_JOINTS];  /* rad/s */
    float range_tol;              /* rad: targets up to this far past a limit are clamped */
    float grip_max;               /* m */
    float grip_speed;             /* m/s */
    float grip_tol;               /* m */
    float home[DHL_MAX_JOINTS];   /* rad: boot pose */
    uint32_t limits_hash;
    uint16_t servo_rate_hz;
    uint16_t state_rate_hz;       /* 0: no stream */
    uint32_t watchdog_us;
    uint8_t fw_version[3];
} dhl_config_t;

typedef struct {
    uint32_t rx_frames, rx_rejected, rx_seq_gaps, tx_frames, tx_dropped;
    uint32_t targets_applied, gripper_applied, watchdog_trips, estops;
} dhl_counters_t;

typedef int (*dhl_send_fn)(void *ctx, const uint8_t *bytes, size_t n); /* 0: not sent (dropped whole) */

typedef enum { DHL_DISABLED = 0, DHL_ENABLED = 1, DHL_FAULT = 2, DHL_ESTOP = 3 } dhl_state_t;

typedef struct {
    const dhl_config_t *cfg;
    dhl_send_fn send;
    void *send_ctx;
    dhl_decoder_t dec;
    dhl_axes_t joints;
    dhl_axes_t grip;
    float grip_v[1];
    uint64_t t0_us, now_us;
    uint64_t wd_deadline_us;     /* valid while ENABLED */
    uint64_t next_state_us;      /* UINT64_MAX: no stream */
    uint32_t servo_period_us;
    dhl_state_t state;
    uint16_t faults;
    bool handshaken, clamped;
    uint16_t tx_seq, last_target_seq, last_rx_seq;
    bool target_seq_valid;
    bool have_host_seq;
    uint16_t host_seq;
    dhl_counters_t counters;
} dhl_mcu_t;

void dhl_mcu_init(dhl_mcu_t *m, const dhl_config_t *cfg, uint64_t now_us, dhl_send_fn send, void *send_ctx);

/* Advance to now_us, having received data[0..n) at now_us; replies go to the send callback.
 * Never fails on any input bytes. Time never runs backwards (an earlier now_us counts as the
 * latest one seen). */
void dhl_mcu_step(dhl_mcu_t *m, const uint8_t *data, size_t n, uint64_t now_us);

/* The latest time at which dhl_mcu_step must run again with no input (stream or watchdog). */
uint64_t dhl_mcu_next_deadline(const dhl_mcu_t *m);

/* The hardware watchdog's warning (the main loop hung): hold, FAULT, fault bit WATCHDOG. */
void dhl_mcu_backstop(dhl_mcu_t *m);

uint8_t dhl_mcu_status(const dhl_mcu_t *m);

#endif
