/* SHA-256 (FIPS 180-4) and HMAC-SHA256 (RFC 2104) for frame signing (docs/protocol.md 9).
 * No allocation; the state is a caller-owned struct. */
#ifndef DHL_SHA256_H
#define DHL_SHA256_H

#include <stddef.h>
#include <stdint.h>

#define DHL_SHA256_LEN 32u
#define DHL_SHA256_BLOCK 64u

typedef struct {
    uint32_t h[8];
    uint64_t bytes;
    uint8_t buf[DHL_SHA256_BLOCK];
    size_t fill;
} dhl_sha256_t;

void dhl_sha256_init(dhl_sha256_t *s);
void dhl_sha256_update(dhl_sha256_t *s, const uint8_t *p, size_t n);
void dhl_sha256_final(dhl_sha256_t *s, uint8_t out[DHL_SHA256_LEN]);

/* HMAC-SHA256(key, msg) into out (32 bytes). key_len <= DHL_SHA256_BLOCK is hashed as is; longer
 * keys are first hashed (RFC 2104). */
void dhl_hmac_sha256(const uint8_t *key, size_t key_len, const uint8_t *msg, size_t n, uint8_t out[DHL_SHA256_LEN]);

/* Constant-time compare of n bytes: 1 if equal. */
int dhl_ct_equal(const uint8_t *a, const uint8_t *b, size_t n);

#endif
