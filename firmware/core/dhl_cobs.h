/* COBS (Cheshire & Baker, 1999) as docs/protocol.md section 2.2 specifies: canonical encoder,
 * tolerant decoder (accepts the extra final 01 group). Pure functions, no allocation. */
#ifndef DHL_COBS_H
#define DHL_COBS_H

#include <stddef.h>
#include <stdint.h>

/* Largest encoding of n bytes (no delimiter): n + max(1, ceil(n / 254)). */
#define DHL_COBS_MAX_ENCODED(n) ((n) + (((n) + 253u) / 254u > 0u ? ((n) + 253u) / 254u : 1u))

/* Encode in[0..n) into out (no 0x00 written). Returns the encoded length, or 0 if it would not
 * fit in cap bytes (a non-empty input always encodes to >= 1 byte). */
size_t dhl_cobs_encode(const uint8_t *in, size_t n, uint8_t *out, size_t cap);

/* Decode one block in[0..n) (without its delimiter) into out. Returns the decoded length in
 * *out_n and 0, or -1 if the block is not valid COBS (empty, a zero byte, a group running past
 * the end) or the result would exceed cap. out may not alias in. */
int dhl_cobs_decode(const uint8_t *in, size_t n, uint8_t *out, size_t cap, size_t *out_n);

#endif
