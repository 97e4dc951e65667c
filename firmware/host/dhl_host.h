/* Helpers shared by the host programs (never built for the board). */
#ifndef DHL_HOST_H
#define DHL_HOST_H

#include <stdint.h>
#include <stdio.h>
#include <string.h>

#include "dhl_mcu.h"

/* Collects the core's output; bounded like the board's transmit queue. */
typedef struct {
    uint8_t buf[65536];
    size_t n;
} host_sink_t;

static inline int host_sink_send(void *ctx, const uint8_t *p, size_t n)
{
    host_sink_t *s = (host_sink_t *)ctx;
    if (n > sizeof s->buf - s->n)
        return 0;
    memcpy(s->buf + s->n, p, n);
    s->n += n;
    return 1;
}

#endif
