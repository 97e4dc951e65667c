#include "dhl_crc32.h"

/* Nibble-wise: a 16-entry table (64 bytes of flash) instead of 1 KiB; two lookups per byte are
 * plenty for frames of at most 264 bytes at a few kHz. Entry i = CRC register after shifting the
 * 4-bit value i through the reflected polynomial 0xEDB88320. */
static const uint32_t crc_nibble[16] = {
    0x00000000u, 0x1DB71064u, 0x3B6E20C8u, 0x26D930ACu, 0x76DC4190u, 0x6B6B51F4u,
    0x4DB26158u, 0x5005713Cu, 0xEDB88320u, 0xF00F9344u, 0xD6D6A3E8u, 0xCB61B38Cu,
    0x9B64C2B0u, 0x86D3D2D4u, 0xA00AE278u, 0xBDBDF21Cu,
};

uint32_t dhl_crc32(const uint8_t *p, size_t n)
{
    uint32_t c = 0xFFFFFFFFu;
    while (n--) {
        c ^= *p++;
        c = (c >> 4) ^ crc_nibble[c & 0xFu];
        c = (c >> 4) ^ crc_nibble[c & 0xFu];
    }
    return c ^ 0xFFFFFFFFu;
}
