/* The firmware's configuration, built from the robot header generated from the robot YAML. */
#ifndef DHL_CONFIG_H
#define DHL_CONFIG_H

#include "dhl_mcu.h"

extern const dhl_config_t dhl_board_config;

#endif
