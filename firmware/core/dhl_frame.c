#include "dhl_frame.h"

#include <string.h>

#include "dhl_cobs.h"
#include "dhl_crc32.h"

_Static_assert(DHL_MAX_BODY == DHL_HEADER_LEN + DHL_MAX_PAYLOAD + DHL_SIG_LEN + DHL_CRC_LEN, "body bound");
_Static_assert(DHL_MAX_ENCODED == DHL_COBS_MAX_ENCODED(DHL_MAX_BODY), "encoded bound");
_Static_assert(DHL_MAX_FRAME == DHL_MAX_ENCODED + 1, "frame bound");
_Static_assert(DHL_MIN_BODY == DHL_HEADER_LEN + DHL_CRC_LEN, "minimum body");
_Static_assert(DHL_SIG_LEN == DHL_SIG_TIMESTAMP_LEN + DHL_MAC_LEN, "signature layout");

void dhl_decoder_init(dhl_decoder_t *d)
{
    memset(d, 0, sizeof *d);
}

uint32_t dhl_rx_dropped(const dhl_rx_stats_t *s)
{
    return s->cobs_errors + s->length_errors + s->crc_errors + s->oversize;
}

static bool decode_block(dhl_decoder_t *d, dhl_frame_t *f)
{
    size_t n = 0;
    const uint8_t *b = d->body;
    if (dhl_cobs_decode(d->block, d->len, d->body, sizeof d->body, &n) != 0) {
        d->stats.cobs_errors++;
        return false;
    }
    if (n < DHL_MIN_ESTOP_BODY) {
        d->stats.length_errors++;
        return false;
    }
    if (dhl_get_u32(b + n - DHL_CRC_LEN) != dhl_crc32(b, n - DHL_CRC_LEN)) {
        d->stats.crc_errors++;
        return false;
    }
    memset(f, 0, sizeof *f);
    f->body = b;
    f->n = n;
    f->version = b[DHL_HDR_OFF_VERSION];
    f->msg_type = b[DHL_HDR_OFF_MSG_TYPE];
    if (n < DHL_MIN_BODY) {
        if (f->msg_type != DHL_MSG_ESTOP) { /* only an e-stop is honoured this short */
            d->stats.length_errors++;
            return false;
        }
        d->stats.frames_ok++;
        return true; /* seq 0, layout not ok */
    }
    d->stats.frames_ok++;
    f->seq = dhl_get_u16(b + DHL_HDR_OFF_SEQ);
    uint8_t length = b[DHL_HDR_OFF_LENGTH];
    if (n < DHL_MIN_BODY + (size_t)length)
        return true; /* CRC good, size does not fit: an ESTOP, or another version's layout */
    size_t extra = n - DHL_MIN_BODY - length;
    if (extra == 0) {
        f->layout_ok = true;
    } else if (extra == DHL_SIG_LEN && f->version == DHL_PROTOCOL_VERSION) {
        size_t end = DHL_HEADER_LEN + (size_t)length;
        f->layout_ok = true;
        f->is_signed = true;
        f->timestamp = 0;
        for (size_t i = 0; i < DHL_SIG_TIMESTAMP_LEN; i++)
            f->timestamp |= (uint64_t)b[end + i] << (8 * i);
        f->mac = b + end + DHL_SIG_TIMESTAMP_LEN;
        f->signed_len = end + DHL_SIG_TIMESTAMP_LEN;
    } else {
        return true;
    }
    f->length = length;
    f->payload = b + DHL_HEADER_LEN;
    return true;
}

bool dhl_decoder_push(dhl_decoder_t *d, uint8_t byte, dhl_frame_t *f)
{
    if (byte != 0) {
        if (d->discarding)
            return false;
        if (d->len >= DHL_MAX_ENCODED) { /* a run longer than any valid frame: drop to the next 0x00 */
            d->stats.oversize++;
            d->discarding = true;
            d->len = 0;
            return false;
        }
        d->block[d->len++] = byte;
        return false;
    }
    if (d->discarding) { /* the oversize run ends here; it was counted once */
        d->discarding = false;
        return false;
    }
    if (d->len == 0) /* empty block: a flush, ignored */
        return false;
    bool ok = decode_block(d, f);
    d->len = 0;
    return ok;
}

size_t dhl_body_encode(uint8_t version, uint8_t msg_type, uint16_t seq, const uint8_t *payload, size_t len,
                       uint8_t *out, size_t cap)
{
    size_t n = DHL_HEADER_LEN + len + DHL_CRC_LEN;
    if (len > DHL_MAX_PAYLOAD || cap < n)
        return 0;
    out[DHL_HDR_OFF_VERSION] = version;
    out[DHL_HDR_OFF_MSG_TYPE] = msg_type;
    dhl_put_u16(out + DHL_HDR_OFF_SEQ, seq);
    out[DHL_HDR_OFF_LENGTH] = (uint8_t)len;
    if (len)
        memcpy(out + DHL_HEADER_LEN, payload, len);
    dhl_put_u32(out + DHL_HEADER_LEN + len, dhl_crc32(out, DHL_HEADER_LEN + len));
    return n;
}

size_t dhl_wire_from_body(const uint8_t *body, size_t n, uint8_t *out, size_t cap)
{
    if (cap < 1)
        return 0;
    size_t m = dhl_cobs_encode(body, n, out, cap - 1);
    if (m == 0)
        return 0;
    out[m] = 0;
    return m + 1;
}

size_t dhl_frame_encode(uint8_t version, uint8_t msg_type, uint16_t seq, const uint8_t *payload, size_t len,
                        uint8_t *out, size_t cap)
{
    uint8_t body[DHL_MAX_BODY];
    size_t n = dhl_body_encode(version, msg_type, seq, payload, len, body, sizeof body);
    return n ? dhl_wire_from_body(body, n, out, cap) : 0;
}
