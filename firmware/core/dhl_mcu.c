#include "dhl_mcu.h"

#include <math.h>
#include <string.h>

#include "dhl_sha256.h"

_Static_assert(DHL_JOINT_STATE_MAX_LEN <= DHL_MAX_PAYLOAD, "the largest JOINT_STATE fits a frame");

_Static_assert(DHL_SET_GOAL_LEN == DHL_SESSION_PREFIX_LEN + 4u * DHL_GOAL_DIM, "SET_GOAL carries DHL_GOAL_DIM float32 values");

#define SEQ_NONE 0xFFFFu /* last_rx_seq before any frame */

/* ------------------------------------------------------------------ time and motion */

static void hold(dhl_mcu_t *m)
{
    dhl_axes_hold(&m->joints);
    dhl_axes_hold(&m->grip);
    m->goal_mode = false; /* every hold ends goals-only mode */
}

/* One step of the on-board policy at the present servo tick: its output is checked like a
 * target (every value finite, else hold and leave goals-only mode; clamped into the limits), so
 * NaN never reaches the actuator. */
static void policy_step(dhl_mcu_t *m)
{
    const dhl_config_t *c = m->cfg;
    float next[DHL_MAX_JOINTS];
    m->policy(m->policy_ctx, m->joints.q, m->joints.target, m->goal, next);
    m->counters.policy_steps++;
    for (uint8_t i = 0; i < c->n_joints; i++) {
        if (!isfinite(next[i])) {
            m->counters.policy_refused++;
            hold(m);
            return;
        }
        next[i] = dhl_clampf(next[i], c->lower[i], c->upper[i]);
    }
    dhl_axes_set_target(&m->joints, next);
}

static void advance(dhl_mcu_t *m, uint64_t t_us)
{
    uint64_t k = (t_us - m->t0_us) / m->servo_period_us; /* servo tick k happens at t0 + k * period */
    while (m->goal_mode && m->next_control_k <= k) { /* the policy at its control ticks, caught up in order */
        dhl_axes_advance(&m->joints, m->next_control_k);
        dhl_axes_advance(&m->grip, m->next_control_k);
        policy_step(m);
        m->next_control_k += m->control_ticks;
    }
    dhl_axes_advance(&m->joints, k);
    dhl_axes_advance(&m->grip, k);
}

static void feed_watchdog(dhl_mcu_t *m)
{
    m->wd_deadline_us = m->now_us + (uint64_t)m->cfg->watchdog_ms * 1000u;
    m->counters.applied++;
}

/* ------------------------------------------------------------------ sessions (docs/protocol.md 5) */

static void end_session(dhl_mcu_t *m)
{
    if (m->state == DHL_STATE_ENABLED) {
        hold(m);
        m->state = DHL_STATE_DISABLED;
    }
    if (m->session)
        m->counters.sessions_ended++;
    m->session = 0;
    m->wd_deadline_us = UINT64_MAX;
}

static void open_session(dhl_mcu_t *m)
{
    uint32_t sid;
    do /* never 0 (no session), never the previous id */
        sid = m->entropy(m->entropy_ctx);
    while (sid == 0 || sid == m->prev_session);
    m->session = m->prev_session = sid;
    m->counter = 0;
    m->last_target_counter = 0;
    m->counters.sessions_opened++;
    feed_watchdog(m);
}

/* ------------------------------------------------------------------ sending */

static void send_msg(dhl_mcu_t *m, uint8_t type, const uint8_t *payload, size_t len)
{
    uint8_t wire[DHL_MAX_FRAME];
    size_t n = dhl_frame_encode(DHL_PROTOCOL_VERSION, type, m->tx_seq, payload, len, wire, sizeof wire);
    m->tx_seq = (uint16_t)(m->tx_seq + 1u);
    if (n && m->send(m->send_ctx, wire, n))
        m->counters.tx_frames++;
    else
        m->counters.tx_dropped++; /* the host sees a sequence gap */
}

static void send_ack(dhl_mcu_t *m, const dhl_frame_t *f, uint32_t counter)
{
    uint8_t p[DHL_ACK_LEN];
    dhl_ack_t a = {.seq = f->seq, .msg_type = f->msg_type, .state = m->state, .counter = counter};
    send_msg(m, DHL_MSG_ACK, p, dhl_ack_pack(&a, p));
}

static void send_nack(dhl_mcu_t *m, const dhl_frame_t *f, uint8_t code, uint8_t detail)
{
    uint8_t p[DHL_NACK_LEN];
    dhl_nack_t a = {.seq = f->seq, .msg_type = f->msg_type, .code = code, .detail = detail};
    m->counters.rx_rejected++;
    send_msg(m, DHL_MSG_NACK, p, dhl_nack_pack(&a, p));
}

uint8_t dhl_mcu_status(const dhl_mcu_t *m)
{
    uint8_t s = 0;
    if (m->session)
        s |= DHL_STATUS_SESSION;
    if (dhl_axes_moving(&m->joints))
        s |= DHL_STATUS_MOVING;
    if (dhl_axes_moving(&m->grip))
        s |= DHL_STATUS_GRIPPER_MOVING;
    if (m->clamped)
        s |= DHL_STATUS_TARGET_CLAMPED;
    if (m->cfg->key_len)
        s |= DHL_STATUS_SIGNING;
    if (m->goal_mode)
        s |= DHL_STATUS_GOAL_MODE;
    return s;
}

static void send_joint_state(dhl_mcu_t *m)
{
    static dhl_joint_state_t js; /* static: 250 bytes off the stack; the core is single-threaded */
    uint8_t p[DHL_JOINT_STATE_MAX_LEN];
    js.t_us = (uint32_t)(m->now_us - m->t0_us);
    js.last_target_counter = m->last_target_counter;
    js.last_rx_seq = m->last_rx_seq;
    js.faults = m->faults;
    js.rx_dropped = (uint16_t)dhl_rx_dropped(&m->dec.stats);
    js.state = m->state;
    js.status = dhl_mcu_status(m);
    js.n = m->cfg->n_joints;
    js.gripper = m->grip.q[0];
    for (uint8_t i = 0; i < js.n; i++) {
        js.positions[i] = m->joints.q[i];
        js.velocities[i] = m->joints.qd[i];
    }
    send_msg(m, DHL_MSG_JOINT_STATE, p, dhl_joint_state_pack(&js, p));
}

static void send_info(dhl_mcu_t *m, uint8_t hello_ok)
{
    const dhl_config_t *c = m->cfg;
    uint8_t p[DHL_INFO_LEN];
    dhl_info_t i = {
        .protocol_version = DHL_PROTOCOL_VERSION, .fw_major = c->fw_version[0], .fw_minor = c->fw_version[1],
        .fw_patch = c->fw_version[2], .n_joints = c->n_joints, .hello_ok = hello_ok, .max_frame = DHL_MAX_FRAME,
        .limits_hash = c->limits_hash, .servo_rate_hz = c->servo_rate_hz, .state_rate_hz = c->state_rate_hz,
        .watchdog_ms = c->watchdog_ms,
        .flags = (uint8_t)((c->key_len ? DHL_INFO_SIGNING_REQUIRED : 0u) | (m->policy ? DHL_INFO_POLICY_ON_MCU : 0u)),
        .implementation = c->implementation, .session_id = hello_ok ? m->session : 0,
    };
    send_msg(m, DHL_MSG_INFO, p, dhl_info_pack(&i, p));
}

/* ------------------------------------------------------------------ commands (docs/protocol.md 6) */

static void estop(dhl_mcu_t *m, const dhl_frame_t *f)
{
    hold(m);
    m->state = DHL_STATE_ESTOP;
    m->faults |= DHL_FAULT_ESTOP;
    m->counters.estops++;
    m->counters.applied++;
    send_ack(m, f, 0);
}

static uint8_t motion_refusal(const dhl_mcu_t *m)
{
    switch (m->state) {
    case DHL_STATE_ESTOP: return DHL_ERR_ESTOPPED;
    case DHL_STATE_FAULT: return DHL_ERR_FAULT_LATCHED;
    case DHL_STATE_DISABLED: return DHL_ERR_NOT_ENABLED;
    default: return 0;
    }
}

static void on_targets(dhl_mcu_t *m, const dhl_frame_t *f, const dhl_set_joint_targets_t *t)
{
    const dhl_config_t *c = m->cfg;
    uint8_t n = c->n_joints;
    if (t->n != n) {
        send_nack(m, f, DHL_ERR_WRONG_JOINT_COUNT, n);
        return;
    }
    for (uint8_t i = 0; i < n; i++) { /* every value finite and in range, then the state */
        float v = t->positions[i];
        if (!isfinite(v)) {
            send_nack(m, f, DHL_ERR_NOT_FINITE, i);
            return;
        }
        if (v < c->lower[i] - c->range_tol || v > c->upper[i] + c->range_tol) {
            send_nack(m, f, DHL_ERR_OUT_OF_RANGE, i);
            return;
        }
    }
    uint8_t refusal = motion_refusal(m);
    if (refusal) {
        send_nack(m, f, refusal, 0);
        return;
    }
    float q[DHL_MAX_JOINTS];
    bool clamped = false;
    for (uint8_t i = 0; i < n; i++) {
        q[i] = dhl_clampf(t->positions[i], c->lower[i], c->upper[i]);
        clamped |= q[i] != t->positions[i];
    }
    m->clamped = clamped;
    m->goal_mode = false; /* the host takes over */
    dhl_axes_set_target(&m->joints, q);
    m->last_target_counter = t->counter;
    m->counters.targets_applied++;
    feed_watchdog(m);
    send_joint_state(m);
    if (t->flags & DHL_TARGET_ACK_REQUESTED)
        send_ack(m, f, t->counter);
}

static void on_gripper(dhl_mcu_t *m, const dhl_frame_t *f, const dhl_set_gripper_t *g)
{
    const dhl_config_t *c = m->cfg;
    float v = g->opening;
    if (!isfinite(v)) {
        send_nack(m, f, DHL_ERR_NOT_FINITE, 0);
        return;
    }
    if (v < -c->grip_tol || v > c->grip_max + c->grip_tol) {
        send_nack(m, f, DHL_ERR_OUT_OF_RANGE, 0);
        return;
    }
    uint8_t refusal = motion_refusal(m);
    if (refusal) {
        send_nack(m, f, refusal, 0);
        return;
    }
    v = dhl_clampf(v, 0.0f, c->grip_max);
    dhl_axes_set_target(&m->grip, &v);
    m->counters.gripper_applied++;
    feed_watchdog(m);
    send_ack(m, f, g->counter);
}

/* SET_GOAL (docs/protocol.md 6.5): goals-only mode, the policy on the MCU */
uint8_t dhl_goal_refusal(const dhl_config_t *c, const float goal[DHL_GOAL_DIM], uint8_t *detail)
{
    *detail = 0;
    for (uint8_t i = 0; i < DHL_GOAL_DIM; i++) {
        if (!isfinite(goal[i])) {
            *detail = i;
            return DHL_ERR_NOT_FINITE;
        }
    }
    /* float64, in the simulator's order: a float32 norm rounds and let goals up to a step past
     * the bound through (host unit test test_goal_refusal); on an M4F this is soft float, once
     * per SET_GOAL */
    const double x = (double)goal[0], y = (double)goal[1], z = (double)goal[2];
    if (sqrt(x * x + y * y + z * z) > c->reach_m)
        return DHL_ERR_OUT_OF_RANGE;
    return 0;
}

static void on_goal(dhl_mcu_t *m, const dhl_frame_t *f, const dhl_set_goal_t *g)
{
    const float v[DHL_GOAL_DIM] = {g->x, g->y, g->z};
    uint8_t detail;
    uint8_t refusal = dhl_goal_refusal(m->cfg, v, &detail);
    if (refusal) { /* checked before the state and before the policy ever sees it */
        send_nack(m, f, refusal, detail);
        return;
    }
    refusal = motion_refusal(m);
    if (refusal) {
        send_nack(m, f, refusal, 0);
        return;
    }
    if (!m->policy) {
        send_nack(m, f, DHL_ERR_NO_POLICY, 0);
        return;
    }
    memcpy(m->goal, v, sizeof v);
    m->counters.goals_applied++;
    feed_watchdog(m);
    send_ack(m, f, g->counter);
    if (!m->goal_mode) { /* the first step now, from the position held (the env's q_target = q) */
        m->goal_mode = true;
        m->clamped = false;
        m->next_control_k = m->joints.k + m->control_ticks;
        dhl_axes_hold(&m->joints);
        policy_step(m);
    }
}

static uint8_t signature_refusal(dhl_mcu_t *m, const dhl_frame_t *f)
{
    const dhl_config_t *c = m->cfg;
    if (!c->key_len)
        return f->is_signed ? DHL_ERR_SIGNATURE_UNEXPECTED : 0;
    if (!f->is_signed)
        return DHL_ERR_UNSIGNED;
    uint8_t mac[DHL_SHA256_LEN];
    dhl_hmac_sha256(c->key, c->key_len, f->body, f->signed_len, mac);
    if (!dhl_ct_equal(mac, f->mac, DHL_MAC_LEN))
        return DHL_ERR_BAD_SIGNATURE;
    if (m->have_timestamp && f->timestamp <= m->last_timestamp)
        return DHL_ERR_STALE_TIMESTAMP;
    m->last_timestamp = f->timestamp;
    m->have_timestamp = true;
    return 0;
}

/* One decoded payload of any host type; the session prefix is at the same place in all of them. */
typedef union {
    dhl_hello_t hello;
    dhl_heartbeat_t heartbeat;
    dhl_enable_t enable;
    dhl_disable_t disable;
    dhl_clear_t clear;
    dhl_get_state_t get_state;
    dhl_end_session_t end_session;
    dhl_set_joint_targets_t targets;
    dhl_set_gripper_t gripper;
    dhl_set_goal_t goal;
} host_msg_t;

/* Unpacks f's payload with the generated code; returns 0 or the NACK code (and its detail). */
static uint8_t unpack(const dhl_frame_t *f, host_msg_t *u, uint8_t *detail)
{
    const uint8_t *p = f->payload;
    size_t n = f->length;
    switch (f->msg_type) {
    case DHL_MSG_HELLO: return dhl_hello_unpack(&u->hello, p, n, detail);
    case DHL_MSG_GET_STATE: return dhl_get_state_unpack(&u->get_state, p, n, detail);
    case DHL_MSG_HEARTBEAT: return dhl_heartbeat_unpack(&u->heartbeat, p, n, detail);
    case DHL_MSG_ENABLE: return dhl_enable_unpack(&u->enable, p, n, detail);
    case DHL_MSG_DISABLE: return dhl_disable_unpack(&u->disable, p, n, detail);
    case DHL_MSG_CLEAR: return dhl_clear_unpack(&u->clear, p, n, detail);
    case DHL_MSG_END_SESSION: return dhl_end_session_unpack(&u->end_session, p, n, detail);
    case DHL_MSG_SET_JOINT_TARGETS: return dhl_set_joint_targets_unpack(&u->targets, p, n, detail);
    case DHL_MSG_SET_GRIPPER: return dhl_set_gripper_unpack(&u->gripper, p, n, detail);
    case DHL_MSG_SET_GOAL: return dhl_set_goal_unpack(&u->goal, p, n, detail);
    default: return DHL_ERR_UNKNOWN_TYPE;
    }
}

/* docs/protocol.md 2.4 from step 5 on (the decoder did COBS, size and CRC) */
static void handle(dhl_mcu_t *m, const dhl_frame_t *f)
{
    m->counters.rx_frames++;
    if (m->have_host_seq && (uint16_t)(f->seq - m->host_seq) != 1u)
        m->counters.rx_seq_gaps++;
    m->have_host_seq = true;
    m->host_seq = f->seq;
    m->last_rx_seq = f->seq;
    if (f->msg_type == DHL_MSG_ESTOP) { /* the e-stop rule: CRC good is all it needs */
        estop(m, f);
        return;
    }
    if (f->version != DHL_PROTOCOL_VERSION) {
        send_nack(m, f, DHL_ERR_VERSION_MISMATCH, DHL_PROTOCOL_VERSION);
        return;
    }
    if (!f->layout_ok) {
        send_nack(m, f, DHL_ERR_BAD_LENGTH, 0);
        return;
    }
    if (!dhl_is_host_type(f->msg_type)) { /* from the schema; every MCU -> host type (>= 0x80) fails */
        send_nack(m, f, DHL_ERR_UNKNOWN_TYPE, 0);
        return;
    }
    uint8_t code = signature_refusal(m, f);
    if (code) {
        send_nack(m, f, code, 0);
        return;
    }
    host_msg_t u;
    uint8_t detail = 0;
    code = unpack(f, &u, &detail);
    if (code) {
        send_nack(m, f, code, detail);
        return;
    }
    uint32_t sid = 0, ctr = 0;
    if (dhl_is_session_type(f->msg_type)) { /* 5.2; the prefix sits at the same place in each */
        sid = dhl_session_id(f->payload);
        ctr = dhl_session_counter(f->payload);
        if (!m->session) {
            send_nack(m, f, DHL_ERR_NO_SESSION, 0);
            return;
        }
        if (sid != m->session) {
            send_nack(m, f, DHL_ERR_BAD_SESSION, 0);
            return;
        }
        if (ctr <= m->counter) {
            send_nack(m, f, DHL_ERR_STALE_COUNTER, 0);
            return;
        }
        m->counter = ctr; /* used even if the command is refused below */
    }
    switch (f->msg_type) {
    case DHL_MSG_SET_JOINT_TARGETS:
        on_targets(m, f, &u.targets);
        break;
    case DHL_MSG_HEARTBEAT:
        feed_watchdog(m);
        break;
    case DHL_MSG_GET_STATE:
        send_joint_state(m);
        break;
    case DHL_MSG_HELLO: {
        end_session(m); /* a new HELLO always ends the open session, arm held */
        bool ok = u.hello.limits_hash == m->cfg->limits_hash && u.hello.n_joints == m->cfg->n_joints;
        if (ok)
            open_session(m);
        send_info(m, ok);
        break;
    }
    case DHL_MSG_ENABLE:
        if (m->state == DHL_STATE_ESTOP) {
            send_nack(m, f, DHL_ERR_ESTOPPED, 0);
        } else if (m->state == DHL_STATE_FAULT) {
            send_nack(m, f, DHL_ERR_FAULT_LATCHED, 0);
        } else {
            if (m->state != DHL_STATE_ENABLED) {
                hold(m); /* start from where the arm is, never from a stale target */
                m->clamped = false;
                m->state = DHL_STATE_ENABLED;
            }
            feed_watchdog(m);
            send_ack(m, f, ctr);
        }
        break;
    case DHL_MSG_DISABLE:
        if (m->state == DHL_STATE_ENABLED) {
            hold(m);
            m->state = DHL_STATE_DISABLED;
        }
        feed_watchdog(m);
        send_ack(m, f, ctr);
        break;
    case DHL_MSG_CLEAR:
        m->faults = 0;
        if (m->state == DHL_STATE_FAULT || m->state == DHL_STATE_ESTOP) {
            hold(m);
            m->state = DHL_STATE_DISABLED;
        }
        feed_watchdog(m);
        send_ack(m, f, ctr);
        break;
    case DHL_MSG_END_SESSION:
        end_session(m);
        send_ack(m, f, ctr);
        break;
    case DHL_MSG_SET_GRIPPER:
        on_gripper(m, f, &u.gripper);
        break;
    case DHL_MSG_SET_GOAL:
        on_goal(m, f, &u.goal);
        break;
    default: /* unreachable: dhl_is_host_type and unpack agree (ESTOP is handled first) */
        send_nack(m, f, DHL_ERR_UNKNOWN_TYPE, 0);
        break;
    }
}

/* ------------------------------------------------------------------ the step */

void dhl_mcu_init(dhl_mcu_t *m, const dhl_config_t *cfg, uint64_t now_us, dhl_send_fn send, void *send_ctx,
                  dhl_entropy_fn entropy, void *entropy_ctx)
{
    memset(m, 0, sizeof *m);
    m->cfg = cfg;
    m->send = send;
    m->send_ctx = send_ctx;
    m->entropy = entropy;
    m->entropy_ctx = entropy_ctx;
    dhl_decoder_init(&m->dec);
    m->servo_period_us = 1000000u / cfg->servo_rate_hz;
    float dt = (float)m->servo_period_us * 1e-6f;
    dhl_axes_init(&m->joints, cfg->n_joints, cfg->v_max, dt, cfg->home, 0);
    m->grip_v[0] = cfg->grip_speed;
    float closed = 0.0f; /* boots closed */
    dhl_axes_init(&m->grip, 1, m->grip_v, dt, &closed, 0);
    m->t0_us = m->now_us = now_us;
    m->state = DHL_STATE_DISABLED;
    m->last_rx_seq = SEQ_NONE;
    m->wd_deadline_us = UINT64_MAX;
    m->next_state_us = cfg->state_rate_hz ? now_us + 1000000u / cfg->state_rate_hz : UINT64_MAX;
    m->control_ticks = cfg->control_period_us / m->servo_period_us;
    if (m->control_ticks == 0)
        m->control_ticks = 1;
}

void dhl_mcu_restarted(dhl_mcu_t *m)
{
    hold(m);
    m->state = DHL_STATE_FAULT;
    m->faults |= DHL_FAULT_RESTART;
}

void dhl_mcu_set_policy(dhl_mcu_t *m, dhl_policy_fn policy, void *ctx)
{
    m->policy = policy;
    m->policy_ctx = ctx;
}

uint64_t dhl_mcu_next_deadline(const dhl_mcu_t *m)
{
    return m->wd_deadline_us < m->next_state_us ? m->wd_deadline_us : m->next_state_us;
}

void dhl_mcu_step(dhl_mcu_t *m, const uint8_t *data, size_t n, uint64_t now_us)
{
    if (now_us < m->now_us)
        now_us = m->now_us; /* the clock never runs backwards */
    m->now_us = now_us;
    if (m->session && now_us >= m->wd_deadline_us) { /* 5.3 */
        advance(m, m->wd_deadline_us); /* hold where the arm was at the deadline, even if seen late */
        if (m->state == DHL_STATE_ENABLED) {
            hold(m);
            m->state = DHL_STATE_FAULT;
            m->faults |= DHL_FAULT_WATCHDOG;
            m->counters.watchdog_trips++;
        }
        end_session(m);
    }
    advance(m, now_us);
    for (size_t i = 0; i < n; i++) {
        dhl_frame_t f;
        if (dhl_decoder_push(&m->dec, data[i], &f))
            handle(m, &f);
    }
    if (now_us >= m->next_state_us) {
        uint32_t period = 1000000u / m->cfg->state_rate_hz;
        send_joint_state(m);
        m->next_state_us += period;
        if (m->next_state_us <= now_us) /* late by more than a period: skip, do not burst */
            m->next_state_us = now_us + period;
    }
}

void dhl_mcu_link_lost(dhl_mcu_t *m, uint64_t now_us)
{
    dhl_mcu_step(m, NULL, 0, now_us);
    end_session(m);
}
