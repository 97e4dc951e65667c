#include "dhl_actuator.h"

#include <string.h>

void dhl_axes_init(dhl_axes_t *a, uint8_t n, const float *v_max, float dt, const float *q_init, uint64_t k)
{
    memset(a, 0, sizeof *a);
    a->n = n > DHL_AXES_MAX ? DHL_AXES_MAX : n;
    a->dt = dt;
    a->v_max = v_max;
    a->k = a->k0 = k;
    for (uint8_t i = 0; i < a->n; i++)
        a->q0[i] = a->target[i] = a->q[i] = q_init[i];
}

static float pos_at(const dhl_axes_t *a, uint8_t i, uint64_t k)
{
    float step = a->v_max[i] * a->dt * (float)(k - a->k0);
    float d = a->target[i] - a->q0[i];
    if (d > step)
        return a->q0[i] + step;
    if (d < -step)
        return a->q0[i] - step;
    return a->target[i]; /* arrived: exactly the target, so "not moving" is an exact test */
}

void dhl_axes_advance(dhl_axes_t *a, uint64_t k)
{
    if (k <= a->k)
        return;
    for (uint8_t i = 0; i < a->n; i++) {
        float prev = pos_at(a, i, k - 1); /* k - 1 >= k0: advance never goes back */
        float step = a->v_max[i] * a->dt;
        a->qd[i] = dhl_clampf(a->target[i] - prev, -step, step) / a->dt;
        a->q[i] = pos_at(a, i, k);
    }
    a->k = k;
}

void dhl_axes_set_target(dhl_axes_t *a, const float *target)
{
    for (uint8_t i = 0; i < a->n; i++) {
        a->q0[i] = a->q[i];
        a->target[i] = target[i];
    }
    a->k0 = a->k;
}

void dhl_axes_hold(dhl_axes_t *a)
{
    dhl_axes_set_target(a, a->q);
    for (uint8_t i = 0; i < a->n; i++)
        a->qd[i] = 0.0f;
}

int dhl_axes_moving(const dhl_axes_t *a)
{
    for (uint8_t i = 0; i < a->n; i++)
        if (a->q[i] != a->target[i])
            return 1;
    return 0;
}
