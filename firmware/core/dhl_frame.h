/* Frames (docs/protocol.md section 2): body = version, msg_type, seq (u16), length, payload,
 * [signature: u48 timestamp, MAC], CRC-32 over everything before it; on the wire COBS(body) 0x00.
 * Bounds, offsets and message layouts come from generated/dhl_protocol.h (the schema).
 *
 * The receiver is a byte-at-a-time state machine with one bounded buffer of DHL_MAX_ENCODED
 * bytes: it never needs more, whatever arrives (section 2.4). It checks COBS, the minimum size
 * and the CRC, in that order, *before* the length field, so that the e-stop rule can hold: a
 * CRC-good block whose type byte is ESTOP stops the arm whatever else it says. */
#ifndef DHL_FRAME_H
#define DHL_FRAME_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#include "dhl_protocol.h"

typedef struct {
    const uint8_t *body;     /* the whole body; valid until the next push */
    size_t n;                /* body bytes, >= DHL_MIN_ESTOP_BODY */
    uint8_t version;
    uint8_t msg_type;
    uint16_t seq;            /* 0 for a body shorter than DHL_MIN_BODY (a short ESTOP) */
    uint8_t length;          /* payload bytes (0 unless layout_ok) */
    const uint8_t *payload;
    bool layout_ok;          /* the size is 9 + L (unsigned) or 9 + L + SIG_LEN (signed, v2 only) */
    bool is_signed;
    uint64_t timestamp;      /* signed frames: u48, 10 us units */
    const uint8_t *mac;      /* signed frames: DHL_MAC_LEN bytes */
    size_t signed_len;       /* signed frames: bytes the MAC covers (header | payload | timestamp) */
} dhl_frame_t;

/* Drop counters of docs/protocol.md 2.4; rx_dropped in JOINT_STATE is their sum. */
typedef struct {
    uint32_t frames_ok;      /* CRC-good blocks */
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

/* Feed one received byte. Returns true when it completed a CRC-good block of at least
 * DHL_MIN_ESTOP_BODY bytes, described by *f; false otherwise (nothing yet, or a block dropped
 * and counted). A CRC-good non-ESTOP body shorter than DHL_MIN_BODY is dropped here (length). */
bool dhl_decoder_push(dhl_decoder_t *d, uint8_t byte, dhl_frame_t *f);

uint32_t dhl_rx_dropped(const dhl_rx_stats_t *s);

/* Body of an unsigned frame into out (cap >= DHL_HEADER_LEN + len + DHL_CRC_LEN); returns its
 * length or 0. */
size_t dhl_body_encode(uint8_t version, uint8_t msg_type, uint16_t seq, const uint8_t *payload, size_t len,
                       uint8_t *out, size_t cap);

/* The bytes to send, COBS(body) + 0x00, into out; returns their count, or 0 if cap is too small
 * or len > DHL_MAX_PAYLOAD. At most DHL_MAX_FRAME bytes. */
size_t dhl_frame_encode(uint8_t version, uint8_t msg_type, uint16_t seq, const uint8_t *payload, size_t len,
                        uint8_t *out, size_t cap);

/* COBS + delimiter of a ready body (e.g. one a test signed). */
size_t dhl_wire_from_body(const uint8_t *body, size_t n, uint8_t *out, size_t cap);

#endif
