/* Frame bounds of docs/protocol.md 2.2. Taken from the header generated from the protocol
 * schema when it exists (one source of truth); the core's static asserts check them. */
#ifndef DHL_BOUNDS_H
#define DHL_BOUNDS_H

#define DHL_HEADER_LEN 5
#define DHL_CRC_LEN 4
#define DHL_MAX_PAYLOAD 255
#define DHL_MAX_BODY 264
#define DHL_MAX_ENCODED 266
#define DHL_MAX_FRAME 267

#endif
