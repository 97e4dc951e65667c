/* CRC-32/ISO-HDLC (zlib, Ethernet, PNG), docs/protocol.md section 2.3.
 * Check value: dhl_crc32("123456789", 9) == 0xCBF43926. */
#ifndef DHL_CRC32_H
#define DHL_CRC32_H

#include <stddef.h>
#include <stdint.h>

#define DHL_CRC32_CHECK 0xCBF43926u

uint32_t dhl_crc32(const uint8_t *p, size_t n);

#endif
