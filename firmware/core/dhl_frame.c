#include "dhl_frame.h"

#include <string.h>

#include "dhl_cobs.h"
#include "dhl_crc32.h"

_Static_assert(DHL_MAX_BODY == DHL_HEADER_LEN + DHL_MAX_PAYLOAD + DHL_CRC_LEN, "body bound");
_Static_assert(DHL_MAX_ENCODED == DHL_COBS_MAX_ENCODED(DHL_MAX_BODY), "encoded bound");
_Static_assert(DHL_MAX_FRAME == DHL_MAX_ENCODED + 1, "frame bound");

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
    if (dhl_cobs_decode(d->block, d->len, d->body, sizeof d->body, &n) != 0) {
        d->stats.cobs_errors++;
        return false;
    }
    if (n < DHL_HEADER_LEN + DHL_CRC_LEN || n != (size_t)DHL_HEADER_LEN + d->body[4] + DHL_CRC_LEN) {
        d->stats.length_errors++;
        return false;
    }
    if (dhl_get_u32(d->body + n - DHL_CRC_LEN) != dhl_crc32(d->body, n - DHL_CRC_LEN)) {
        d->stats.crc_errors++;
        return false;
    }
    d->stats.frames_ok++;
    f->version = d->body[0];
    f->msg_type = d->body[1];
    f->seq = dhl_get_u16(d->body + 2);
    f->length = d->body[4];
    f->payload = d->body + DHL_HEADER_LEN;
    f->body = d->body;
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
    out[0] = version;
    out[1] = msg_type;
    dhl_put_u16(out + 2, seq);
    out[4] = (uint8_t)len;
    if (len)
        memcpy(out + DHL_HEADER_LEN, payload, len);
    dhl_put_u32(out + DHL_HEADER_LEN + len, dhl_crc32(out, DHL_HEADER_LEN + len));
    return n;
}

size_t dhl_frame_encode(uint8_t version, uint8_t msg_type, uint16_t seq, const uint8_t *payload, size_t len,
                        uint8_t *out, size_t cap)
{
    uint8_t body[DHL_MAX_BODY];
    size_t n = dhl_body_encode(version, msg_type, seq, payload, len, body, sizeof body);
    if (n == 0 || cap < 1)
        return 0;
    size_t m = dhl_cobs_encode(body, n, out, cap - 1);
    if (m == 0)
        return 0;
    out[m] = 0;
    return m + 1;
}

float dhl_get_f32(const uint8_t *p)
{
    uint32_t u = dhl_get_u32(p);
    float v;
    memcpy(&v, &u, sizeof v);
    return v;
}

void dhl_put_f32(uint8_t *p, float v)
{
    uint32_t u;
    memcpy(&u, &v, sizeof u);
    dhl_put_u32(p, u);
}
