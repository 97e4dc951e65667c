/* Which implementation this board is, for INFO.implementation (docs/protocol.md): an STM32F405/F407 board (QEMU netduinoplus2 runs it too). */
#ifndef DHL_BOARD_IMPL_H
#define DHL_BOARD_IMPL_H
#include "dhl_protocol.h"
#define DHL_BOARD_IMPLEMENTATION DHL_IMPL_STM32F4
#endif
