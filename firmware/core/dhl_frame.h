/* Frames (docs/protocol.md section 2): body = version, msg_type, seq (u16 LE), length, payload,
 * CRC-32 (LE) over header and payload; on the wire COBS(body) then 0x00.
 *
 * The receiver is a byte-at-a-time state machine with one bounded buffer of DHL_MAX_ENCODED
 * bytes: it never needs more, whatever arrives (section 2.4). */
#ifndef DHL_FRAME_H
#define DHL_FRAME_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#include "dhl_bounds.h"

typedef struct {
    uint8_t version;
    uint8_t msg_type;
    uint16_t seq;
    uint8_t length;          /* payload bytes */
    const uint8_t *payload;  /* points into the decoder's body buffer: valid until the next push */
    const uint8_t *body;     /* the whole body (header + payload + CRC), DHL_HEADER_LEN + length + DHL_CRC_LEN bytes */
} dhl_frame_t;

/* Drop counters of docs/protocol.md 2.4; rx_dropped in JOINT_STATE is their sum. */
typedef struct {
    uint32_t frames_ok;
    uint32_t cobs_errors;
    uint32_t length_errors;
    uint32_t crc_errors;
    uint32_t oversize;
} dhl_rx_stats_t;

typedef struct {
    uint8_t block[DHL_MAX_ENCODED];
    uint8_t body[DHL_MAX_BODY];
    uint16_t len;        /* bytes in block */
    bool discarding;     /* an oversize run: drop everything up to the next 0x00 */
    dhl_rx_stats_t stats;
} dhl_decoder_t;

void dhl_decoder_init(dhl_decoder_t *d);

/* Feed one received byte. Returns true when it completed a valid frame (COBS, length and CRC
 * good), described by *f; false otherwise (nothing yet, or a block dropped and counted). */
bool dhl_decoder_push(dhl_decoder_t *d, uint8_t byte, dhl_frame_t *f);

uint32_t dhl_rx_dropped(const dhl_rx_stats_t *s);

/* Body of a frame into out (cap >= DHL_HEADER_LEN + len + DHL_CRC_LEN); returns its length or 0. */
size_t dhl_body_encode(uint8_t version, uint8_t msg_type, uint16_t seq, const uint8_t *payload, size_t len,
                       uint8_t *out, size_t cap);

/* The bytes to send, COBS(body) + 0x00, into out; returns their count, or 0 if cap is too small
 * or len > DHL_MAX_PAYLOAD. At most DHL_MAX_FRAME bytes. */
size_t dhl_frame_encode(uint8_t version, uint8_t msg_type, uint16_t seq, const uint8_t *payload, size_t len,
                        uint8_t *out, size_t cap);

/* Little-endian field access (the wire is LE whatever the core's byte order). */
static inline uint16_t dhl_get_u16(const uint8_t *p) { return (uint16_t)(p[0] | (p[1] << 8)); }
static inline uint32_t dhl_get_u32(const uint8_t *p)
{
    return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) | ((uint32_t)p[3] << 24);
}
static inline void dhl_put_u16(uint8_t *p, uint16_t v) { p[0] = (uint8_t)v; p[1] = (uint8_t)(v >> 8); }
static inline void dhl_put_u32(uint8_t *p, uint32_t v)
{
    p[0] = (uint8_t)v; p[1] = (uint8_t)(v >> 8); p[2] = (uint8_t)(v >> 16); p[3] = (uint8_t)(v >> 24);
}
float dhl_get_f32(const uint8_t *p);
void dhl_put_f32(uint8_t *p, float v);

#endif
