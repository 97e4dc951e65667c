/* Which implementation this board is, for INFO.implementation (docs/protocol.md): QEMU's mps2-an386 (Cortex-M4F). */
#ifndef DHL_BOARD_IMPL_H
#define DHL_BOARD_IMPL_H
#include "dhl_protocol.h"
#define DHL_BOARD_IMPLEMENTATION DHL_IMPL_QEMU_MPS2_AN386
#endif
