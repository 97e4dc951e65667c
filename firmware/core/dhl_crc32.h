/* CRC-32/ISO-HDLC (zlib, Ethernet, PNG), docs/protocol.md section 2.3.
 * Check value: dhl_crc32("123456789", 9) == DHL_CRC32_CHECK (generated/dhl_protocol.h). */
#ifndef DHL_CRC32_H
#define DHL_CRC32_H

#include <stddef.h>
#include <stdint.h>

uint32_t dhl_crc32(const uint8_t *p, size_t n);

#endif
