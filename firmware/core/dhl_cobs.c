#include "dhl_cobs.h"

size_t dhl_cobs_encode(const uint8_t *in, size_t n, uint8_t *out, size_t cap)
{
    /* the reference encoder of docs/protocol.md 2.2, with a capacity check on every write */
    size_t o = 1, ci = 0;
    uint8_t code = 1;
    if (cap == 0)
        return 0;
    for (size_t k = 0; k < n; k++) {
        uint8_t b = in[k];
        if (b != 0) {
            if (o >= cap)
                return 0;
            out[o++] = b;
            code++;
        }
        if (b == 0 || code == 0xFF) {
            out[ci] = code;
            code = 1;
            ci = o;
            if (b == 0 || k != n - 1) {
                if (o >= cap)
                    return 0;
                out[o++] = 0; /* placeholder for the next code byte */
            }
        }
    }
    if (ci < o)
        out[ci] = code;
    return o;
}

int dhl_cobs_decode(const uint8_t *in, size_t n, uint8_t *out, size_t cap, size_t *out_n)
{
    size_t i = 0, o = 0;
    if (n == 0)
        return -1;
    while (i < n) {
        uint8_t code = in[i];
        if (code == 0 || (size_t)code > n - i)
            return -1;
        size_t j = i + code;
        for (size_t k = i + 1; k < j; k++) {
            if (in[k] == 0 || o >= cap)
                return -1;
            out[o++] = in[k];
        }
        i = j;
        if (code != 0xFF && i < n) {
            if (o >= cap)
                return -1;
            out[o++] = 0;
        }
    }
    *out_n = o;
    return 0;
}
