/* The MCU firmware's portable core: protocol v2's session and safety state machine
 * (docs/protocol.md sections 2.4, 5, 6, 7), the mirror of the executable specification
 * dhlearn/mcu/firmware.py.
 *
 * No I/O and no clock: dhl_mcu_step() takes the received bytes and the time in microseconds,
 * and hands the frames to send to a callback; session ids come from an entropy callback. The
 * same code runs on the board (board/) and in the host build under the sanitizers (host/). No
 * dynamic allocation: every buffer is a member. */
#ifndef DHL_MCU_H
#define DHL_MCU_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#include "dhl_actuator.h"
#include "dhl_frame.h"
#include "dhl_protocol.h"

#define DHL_GOAL_DIM 3 /* SET_GOAL's tool-point goal: x, y, z */

/* What the firmware enforces, from the robot config (dhl_config.c: the generated dhl_robot.h). */
typedef struct {
    uint8_t n_joints;
    const float *lower;           /* (n,) rad */
    const float *upper;           /* (n,) rad */
    const float *v_max;           /* (n,) rad/s */
    const float *home;            /* (n,) rad: boot pose */
    float range_tol;              /* rad: targets up to this far past a limit are clamped */
    float grip_max;               /* m */
    float grip_speed;             /* m/s */
    float grip_tol;               /* m */
    uint32_t limits_hash;
    uint16_t servo_rate_hz;
    uint16_t state_rate_hz;       /* 0: no stream */
    uint16_t watchdog_ms;         /* session watchdog */
    uint8_t fw_version[3];
    uint8_t implementation;       /* DHL_IMPL_*: INFO.implementation, from the board layer */
    uint32_t control_period_us;   /* the robot's control period: the on-board policy's rate */
    double reach_m;               /* m, float64 as the spec's bound: SET_GOAL's |goal| beyond this is OUT_OF_RANGE */
    const uint8_t *key;           /* signing key, DHL_MIN_KEY_LEN..DHL_MAX_KEY_LEN bytes; NULL: none */
    size_t key_len;
} dhl_config_t;

typedef struct {
    uint32_t rx_frames, rx_rejected, rx_seq_gaps, tx_frames, tx_dropped;
    uint32_t targets_applied, gripper_applied, watchdog_trips, estops;
    uint32_t sessions_opened, sessions_ended;
    uint32_t applied; /* every command that changed state or fed the watchdog (the fuzz counts these) */
    uint32_t goals_applied, policy_steps, policy_refused; /* goals-only mode (docs/protocol.md 6.5) */
} dhl_counters_t;

/* The on-board policy (goals-only mode): q, q_target (n,) rad, goal (3,) m -> q_target_next (n,)
 * rad. The core checks its output (finite, else hold; clamped into the limits) before the actuator. */
typedef void (*dhl_policy_fn)(void *ctx, const float *q, const float *q_target, const float *goal, float *q_target_next);

typedef int (*dhl_send_fn)(void *ctx, const uint8_t *bytes, size_t n); /* 0: not sent (dropped whole) */
typedef uint32_t (*dhl_entropy_fn)(void *ctx);                         /* 32 fresh bits */

typedef struct {
    const dhl_config_t *cfg;
    dhl_send_fn send;
    void *send_ctx;
    dhl_entropy_fn entropy;
    void *entropy_ctx;
    dhl_decoder_t dec;
    dhl_axes_t joints;
    dhl_axes_t grip;
    float grip_v[1];
    uint64_t t0_us, now_us;
    uint64_t wd_deadline_us;     /* UINT64_MAX: no session */
    uint64_t next_state_us;      /* UINT64_MAX: no stream */
    uint32_t servo_period_us;
    uint8_t state;               /* DHL_STATE_* */
    uint16_t faults;             /* DHL_FAULT_* */
    bool clamped;
    uint32_t session, prev_session; /* 0: none */
    uint32_t counter;            /* last counter accepted in the open session */
    uint32_t last_target_counter;
    uint64_t last_timestamp;     /* newest signature timestamp accepted since boot */
    bool have_timestamp;
    uint16_t tx_seq, last_rx_seq;
    bool have_host_seq;
    uint16_t host_seq;
    dhl_policy_fn policy;        /* NULL: no on-board policy (SET_GOAL is NACKed NO_POLICY) */
    void *policy_ctx;
    bool goal_mode;              /* the policy drives the joints toward goal (ends on any hold) */
    float goal[DHL_GOAL_DIM];    /* m */
    uint32_t control_ticks;      /* servo ticks per control period */
    uint64_t next_control_k;     /* servo tick of the next policy step */
    dhl_counters_t counters;
} dhl_mcu_t;

void dhl_mcu_init(dhl_mcu_t *m, const dhl_config_t *cfg, uint64_t now_us, dhl_send_fn send, void *send_ctx,
                  dhl_entropy_fn entropy, void *entropy_ctx);

/* Advance to now_us, having received data[0..n) at now_us; replies go to the send callback.
 * Never fails on any input bytes. Time never runs backwards (an earlier now_us counts as the
 * latest one seen). */
void dhl_mcu_step(dhl_mcu_t *m, const uint8_t *data, size_t n, uint64_t now_us);

/* The latest time at which dhl_mcu_step must run again with no input (stream or watchdog). */
uint64_t dhl_mcu_next_deadline(const dhl_mcu_t *m);

/* The link to the host is gone (a board with a link-detect line, USB detach): the session ends. */
void dhl_mcu_link_lost(dhl_mcu_t *m, uint64_t now_us);

/* After dhl_mcu_init, on a boot that follows a reset without a power cycle (board_restarted):
 * FAULT with DHL_FAULT_RESTART latched until CLEAR, so a host never finds the arm it was driving
 * simply DISABLED with no reason given. */
void dhl_mcu_restarted(dhl_mcu_t *m);

uint8_t dhl_mcu_status(const dhl_mcu_t *m);

/* SET_GOAL's goal check (docs/protocol.md 6.5 steps 1-2), before the state and the policy:
 * 0 if goal (x, y, z) m is finite and within c->reach_m of the base, else DHL_ERR_NOT_FINITE
 * (*detail = the first non-finite axis) or DHL_ERR_OUT_OF_RANGE (*detail = 0). */
uint8_t dhl_goal_refusal(const dhl_config_t *c, const float goal[DHL_GOAL_DIM], uint8_t *detail);

/* Compile-time board choice: an exported policy whose boot self-test passed (app/main.c). */
void dhl_mcu_set_policy(dhl_mcu_t *m, dhl_policy_fn policy, void *ctx);

#endif
