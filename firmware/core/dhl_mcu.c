#include "dhl_mcu.h"

#include <math.h>
#include <string.h>

#include "dhl_msg.h"

_Static_assert(DHL_LEN_JOINT_STATE(DHL_MAX_JOINTS) <= DHL_MAX_PAYLOAD, "the largest JOINT_STATE fits a frame");

static const uint16_t SEQ_NONE = 0xFFFF; /* last_target_seq / last_rx_seq before any */

/* ------------------------------------------------------------------ time and motion */

static uint64_t tick_at(const dhl_mcu_t *m, uint64_t t_us)
{
    /* servo tick k happens at t0 + k * period */
    return (t_us - m->t0_us) / m->servo_period_us;
}

static void advance(dhl_mcu_t *m, uint64_t t_us)
{
    uint64_t k = tick_at(m, t_us);
    dhl_axes_advance(&m->joints, k);
    dhl_axes_advance(&m->grip, k);
}

static void hold(dhl_mcu_t *m)
{
    dhl_axes_hold(&m->joints);
    dhl_axes_hold(&m->grip);
}

static void feed_watchdog(dhl_mcu_t *m) { m->wd_deadline_us = m->now_us + m->cfg->watchdog_us; }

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

static void send_ack(dhl_mcu_t *m, const dhl_frame_t *f)
{
    uint8_t p[DHL_LEN_ACK];
    dhl_put_u16(p, f->seq);
    p[2] = f->msg_type;
    p[3] = (uint8_t)m->state;
    send_msg(m, DHL_MSG_ACK, p, sizeof p);
}

static void send_nack(dhl_mcu_t *m, const dhl_frame_t *f, uint8_t code, uint8_t detail)
{
    uint8_t p[DHL_LEN_NACK];
    m->counters.rx_rejected++;
    dhl_put_u16(p, f->seq);
    p[2] = f->msg_type;
    p[3] = code;
    p[4] = detail;
    p[5] = 0;
    send_msg(m, DHL_MSG_NACK, p, sizeof p);
}

uint8_t dhl_mcu_status(const dhl_mcu_t *m)
{
    uint8_t s = 0;
    if (m->handshaken)
        s |= DHL_STATUS_HANDSHAKEN;
    if (dhl_axes_moving(&m->joints))
        s |= DHL_STATUS_MOVING;
    if (dhl_axes_moving(&m->grip))
        s |= DHL_STATUS_GRIPPER_MOVING;
    if (m->clamped)
        s |= DHL_STATUS_TARGET_CLAMPED;
    return s;
}

static void send_joint_state(dhl_mcu_t *m)
{
    uint8_t p[DHL_LEN_JOINT_STATE(DHL_MAX_JOINTS)];
    uint8_t n = m->cfg->n_joints;
    dhl_put_u32(p, (uint32_t)(m->now_us - m->t0_us));
    dhl_put_u16(p + 4, m->last_target_seq);
    dhl_put_u16(p + 6, m->last_rx_seq);
    dhl_put_u16(p + 8, m->faults);
    dhl_put_u16(p + 10, (uint16_t)dhl_rx_dropped(&m->dec.stats));
    p[12] = (uint8_t)m->state;
    p[13] = dhl_mcu_status(m);
    p[14] = n;
    p[15] = 0;
    dhl_put_f32(p + 16, m->grip.q[0]);
    for (uint8_t i = 0; i < n; i++) {
        dhl_put_f32(p + 20 + 4 * i, m->joints.q[i]);
        dhl_put_f32(p + 20 + 4 * n + 4 * i, m->joints.qd[i]);
    }
    send_msg(m, DHL_MSG_JOINT_STATE, p, DHL_LEN_JOINT_STATE(n));
}

static void send_info(dhl_mcu_t *m, uint8_t hello_ok)
{
    const dhl_config_t *c = m->cfg;
    uint8_t p[DHL_LEN_INFO];
    uint32_t wd_ms = (c->watchdog_us + 500u) / 1000u;
    p[0] = DHL_PROTOCOL_VERSION;
    p[1] = c->fw_version[0];
    p[2] = c->fw_version[1];
    p[3] = c->fw_version[2];
    p[4] = c->n_joints;
    p[5] = hello_ok;
    dhl_put_u16(p + 6, DHL_MAX_FRAME);
    dhl_put_u32(p + 8, c->limits_hash);
    dhl_put_u16(p + 12, c->servo_rate_hz);
    dhl_put_u16(p + 14, c->state_rate_hz);
    dhl_put_u16(p + 16, (uint16_t)(wd_ms > 0xFFFFu ? 0xFFFFu : wd_ms));
    dhl_put_u16(p + 18, 0);
    send_msg(m, DHL_MSG_INFO, p, sizeof p);
}

/* ------------------------------------------------------------------ commands */

static uint8_t motion_refusal(const dhl_mcu_t *m)
{
    switch (m->state) {
    case DHL_ESTOP: return DHL_ERR_ESTOPPED;
    case DHL_FAULT: return DHL_ERR_FAULT_LATCHED;
    case DHL_DISABLED: return DHL_ERR_NOT_ENABLED;
    default: return 0;
    }
}

static void on_targets(dhl_mcu_t *m, const dhl_frame_t *f)
{
    const dhl_config_t *c = m->cfg;
    uint8_t n = c->n_joints;
    if (f->length < 2 || f->length != DHL_LEN_SET_JOINT_TARGETS(f->payload[1])) {
        send_nack(m, f, DHL_ERR_BAD_LENGTH, 0);
        return;
    }
    if (f->payload[1] != n) {
        send_nack(m, f, DHL_ERR_WRONG_JOINT_COUNT, n);
        return;
    }
    float q[DHL_MAX_JOINTS];
    for (uint8_t i = 0; i < n; i++) {
        /* the order of docs/protocol.md 5.3: all values finite and in range, then the state */
        q[i] = dhl_get_f32(f->payload + 2 + 4 * i);
        if (!isfinite(q[i])) {
            send_nack(m, f, DHL_ERR_NOT_FINITE, i);
            return;
        }
        if (q[i] < c->lower[i] - c->range_tol || q[i] > c->upper[i] + c->range_tol) {
            send_nack(m, f, DHL_ERR_OUT_OF_RANGE, i);
            return;
        }
    }
    uint8_t refusal = motion_refusal(m);
    if (refusal) {
        send_nack(m, f, refusal, 0);
        return;
    }
    uint16_t ahead = (uint16_t)(f->seq - m->last_target_seq);
    if (m->target_seq_valid && !(ahead > 0 && ahead < 0x8000u)) {
        send_nack(m, f, DHL_ERR_STALE_SEQ, 0); /* a duplicate or older target never moves the arm */
        return;
    }
    bool clamped = false;
    for (uint8_t i = 0; i < n; i++) {
        float v = dhl_clampf(q[i], c->lower[i], c->upper[i]);
        clamped |= v != q[i];
        q[i] = v;
    }
    m->clamped = clamped;
    dhl_axes_set_target(&m->joints, q);
    m->last_target_seq = f->seq;
    m->target_seq_valid = true;
    m->counters.targets_applied++;
    feed_watchdog(m);
    send_joint_state(m);
    if (f->payload[0] & DHL_FLAG_ACK_REQUESTED)
        send_ack(m, f);
}

static void on_gripper(dhl_mcu_t *m, const dhl_frame_t *f)
{
    const dhl_config_t *c = m->cfg;
    float g = dhl_get_f32(f->payload + 1);
    if (!isfinite(g)) {
        send_nack(m, f, DHL_ERR_NOT_FINITE, 0);
        return;
    }
    if (g < -c->grip_tol || g > c->grip_max + c->grip_tol) {
        send_nack(m, f, DHL_ERR_OUT_OF_RANGE, 0);
        return;
    }
    uint8_t refusal = motion_refusal(m);
    if (refusal) {
        send_nack(m, f, refusal, 0);
        return;
    }
    g = dhl_clampf(g, 0.0f, c->grip_max);
    dhl_axes_set_target(&m->grip, &g);
    m->counters.gripper_applied++;
    feed_watchdog(m);
    send_ack(m, f);
}

static int expected_length(uint8_t type)
{
    switch (type) {
    case DHL_MSG_HELLO: return DHL_LEN_HELLO;
    case DHL_MSG_HEARTBEAT: case DHL_MSG_ENABLE: case DHL_MSG_DISABLE: case DHL_MSG_ESTOP:
    case DHL_MSG_CLEAR: case DHL_MSG_GET_STATE: return 0;
    case DHL_MSG_SET_GRIPPER: return DHL_LEN_SET_GRIPPER;
    case DHL_MSG_SET_JOINT_TARGETS: return -1; /* depends on n: checked by its handler */
    default: return -2;
    }
}

static void handle(dhl_mcu_t *m, const dhl_frame_t *f)
{
    m->counters.rx_frames++;
    if (m->have_host_seq && (uint16_t)(f->seq - m->host_seq) != 1u)
        m->counters.rx_seq_gaps++;
    m->have_host_seq = true;
    m->host_seq = f->seq;
    m->last_rx_seq = f->seq;
    if (f->version != DHL_PROTOCOL_VERSION) {
        send_nack(m, f, DHL_ERR_VERSION_MISMATCH, DHL_PROTOCOL_VERSION);
        return;
    }
    int want = f->msg_type >= 0x80 ? -2 : expected_length(f->msg_type);
    if (want == -2) {
        send_nack(m, f, DHL_ERR_UNKNOWN_TYPE, 0);
        return;
    }
    if (want >= 0 && f->length != want) {
        send_nack(m, f, DHL_ERR_BAD_LENGTH, 0);
        return;
    }
    switch (f->msg_type) {
    case DHL_MSG_SET_JOINT_TARGETS:
        on_targets(m, f);
        break;
    case DHL_MSG_HEARTBEAT:
        feed_watchdog(m);
        break;
    case DHL_MSG_GET_STATE:
        send_joint_state(m);
        break;
    case DHL_MSG_HELLO: {
        bool ok = dhl_get_u32(f->payload) == m->cfg->limits_hash && f->payload[4] == m->cfg->n_joints;
        m->handshaken = ok;
        m->target_seq_valid = false; /* a new host session starts here */
        if (!ok && m->state == DHL_ENABLED) {
            hold(m); /* a host that disagrees on the limits may not drive the arm */
            m->state = DHL_DISABLED;
        }
        send_info(m, ok);
        break;
    }
    case DHL_MSG_ENABLE:
        if (m->state == DHL_ESTOP) {
            send_nack(m, f, DHL_ERR_ESTOPPED, 0);
        } else if (m->state == DHL_FAULT) {
            send_nack(m, f, DHL_ERR_FAULT_LATCHED, 0);
        } else if (!m->handshaken) {
            send_nack(m, f, DHL_ERR_NOT_HANDSHAKEN, 0);
        } else {
            if (m->state != DHL_ENABLED) {
                hold(m); /* start from where the arm is, never from a stale target */
                m->clamped = false;
                m->state = DHL_ENABLED;
            }
            m->target_seq_valid = false;
            feed_watchdog(m);
            send_ack(m, f);
        }
        break;
    case DHL_MSG_DISABLE:
        if (m->state == DHL_ENABLED) {
            hold(m);
            m->state = DHL_DISABLED;
        }
        send_ack(m, f);
        break;
    case DHL_MSG_ESTOP:
        hold(m);
        m->state = DHL_ESTOP;
        m->faults |= DHL_FAULT_ESTOP;
        m->counters.estops++;
        send_ack(m, f);
        break;
    case DHL_MSG_CLEAR:
        m->faults = 0;
        if (m->state == DHL_FAULT || m->state == DHL_ESTOP) {
            hold(m);
            m->state = DHL_DISABLED;
        }
        send_ack(m, f);
        break;
    case DHL_MSG_SET_GRIPPER:
        on_gripper(m, f);
        break;
    default:
        send_nack(m, f, DHL_ERR_UNKNOWN_TYPE, 0);
        break;
    }
}

/* ------------------------------------------------------------------ the step */

void dhl_mcu_init(dhl_mcu_t *m, const dhl_config_t *cfg, uint64_t now_us, dhl_send_fn send, void *send_ctx)
{
    memset(m, 0, sizeof *m);
    m->cfg = cfg;
    m->send = send;
    m->send_ctx = send_ctx;
    dhl_decoder_init(&m->dec);
    m->servo_period_us = 1000000u / cfg->servo_rate_hz;
    float dt = (float)m->servo_period_us * 1e-6f;
    dhl_axes_init(&m->joints, cfg->n_joints, cfg->v_max, dt, cfg->home, 0);
    m->grip_v[0] = cfg->grip_speed;
    float closed = 0.0f; /* boots closed */
    dhl_axes_init(&m->grip, 1, m->grip_v, dt, &closed, 0);
    m->t0_us = m->now_us = now_us;
    m->state = DHL_DISABLED;
    m->last_target_seq = m->last_rx_seq = SEQ_NONE;
    m->next_state_us = cfg->state_rate_hz ? now_us + 1000000u / cfg->state_rate_hz : UINT64_MAX;
}

uint64_t dhl_mcu_next_deadline(const dhl_mcu_t *m)
{
    uint64_t wd = m->state == DHL_ENABLED ? m->wd_deadline_us : UINT64_MAX;
    return wd < m->next_state_us ? wd : m->next_state_us;
}

void dhl_mcu_backstop(dhl_mcu_t *m)
{
    hold(m);
    m->state = DHL_FAULT;
    m->faults |= DHL_FAULT_WATCHDOG;
    m->counters.watchdog_trips++;
}

void dhl_mcu_step(dhl_mcu_t *m, const uint8_t *data, size_t n, uint64_t now_us)
{
    if (now_us < m->now_us)
        now_us = m->now_us; /* the clock never runs backwards */
    m->now_us = now_us;
    if (m->state == DHL_ENABLED && now_us >= m->wd_deadline_us) {
        /* hold where the arm was at the deadline, even if this check runs late */
        advance(m, m->wd_deadline_us);
        dhl_mcu_backstop(m);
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
