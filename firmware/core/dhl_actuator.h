/* The actuator model of dhlearn/actuator.py (docs/protocol.md 5.4), in float32: every servo tick
 * of dt each axis moves toward its target by at most v_max * dt.
 *
 * Because the target is constant between commands, k ticks land exactly where one move of
 * k * dt does; so the position is computed from where the present segment started,
 *     q(k) = q0 + clip(target - q0, -v_max dt (k - k0), +v_max dt (k - k0)),
 * not accumulated tick by tick: float32 rounding does not pile up over a long move, and a main
 * loop that fell behind catches up in one step. */
#ifndef DHL_ACTUATOR_H
#define DHL_ACTUATOR_H

#include <stdint.h>

#include "dhl_protocol.h"

#define DHL_AXES_MAX DHL_MAX_JOINTS /* the most joints a JOINT_STATE can carry */

typedef struct {
    uint8_t n;
    float dt;                   /* s, servo period */
    const float *v_max;         /* (n,) rad/s (or m/s), > 0 */
    uint64_t k;                 /* last servo tick computed */
    uint64_t k0;                /* tick at which the present segment started */
    float q0[DHL_AXES_MAX];     /* position at tick k0 */
    float target[DHL_AXES_MAX]; /* inside the limits */
    float q[DHL_AXES_MAX];      /* position at tick k */
    float qd[DHL_AXES_MAX];     /* mean velocity over the last tick */
} dhl_axes_t;

void dhl_axes_init(dhl_axes_t *a, uint8_t n, const float *v_max, float dt, const float *q_init, uint64_t k);

/* Advance to servo tick k (no-op if k is not later than the last one). */
void dhl_axes_advance(dhl_axes_t *a, uint64_t k);

/* A new target from the present tick on (takes effect from the next tick). */
void dhl_axes_set_target(dhl_axes_t *a, const float *target);

/* Hold: target := present position, velocities 0. */
void dhl_axes_hold(dhl_axes_t *a);

/* True if some axis is not at its target (an arrived axis sits exactly on it). */
int dhl_axes_moving(const dhl_axes_t *a);

static inline float dhl_clampf(float v, float lo, float hi) { return v < lo ? lo : (v > hi ? hi : v); }

#endif
