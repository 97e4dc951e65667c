/* The host build of the core (unit tests, fuzz, driver under the sanitizers) is no board: it
 * answers INFO.implementation = UNKNOWN (docs/protocol.md). */
#ifndef DHL_BOARD_IMPL_H
#define DHL_BOARD_IMPL_H
#include "dhl_protocol.h"
#define DHL_BOARD_IMPLEMENTATION DHL_IMPL_UNKNOWN
#endif
