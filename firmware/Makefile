# dhlearn MCU firmware. One command builds the QEMU image and reports its flash and RAM use:
#   make -C firmware                 # build/mps2_an386/dhl_fw.elf (QEMU -M mps2-an386) and
#                                    # build/stm32f4/dhl_fw.elf (STM32F405/F407; make stm32f4 adds .bin)
#   make -C firmware host            # the core on the host under ASan + UBSan: build/host/*
#   make -C firmware check           # host unit tests + a short fuzz run
#   make -C firmware O=/tmp/fw ...   # build somewhere else (the tests do)
#   make -C firmware WATCHDOG=test   # a test build: the schema's test_watchdog_periods instead of
#                                    # watchdog_periods (generated/dhl_robot.h); never ship it
# Toolchain: gcc-arm-none-eabi + libnewlib-arm-none-eabi (scripts/setup.sh installs them).

O ?= build
CROSS ?= arm-none-eabi-
HOSTCC ?= gcc

GEN := generated
CORE_SRC := core/dhl_cobs.c core/dhl_crc32.c core/dhl_frame.c core/dhl_actuator.c core/dhl_sha256.c core/dhl_mcu.c
WARN := -std=c11 -Wall -Wextra -Werror -Wshadow -Wdouble-promotion -Wformat=2 -Wundef -Wstrict-prototypes

# generated/ comes from the protocol schema (python -m dhlearn.protocol.codegen): message
# layouts (dhl_protocol.h) and the robot's limits, rates and limits hash (dhl_robot.h).
GEN_H := $(GEN)/dhl_protocol.h $(GEN)/dhl_robot.h
INC := -Icore -Iboard -I$(GEN)
# Signing: make KEY=path/to/keyfile (hex, as docs/protocol.md 9) compiles the key in (never commit it).
ifneq ($(KEY),)
KEY_H := $(O)/key/dhl_key.h
KEY_DEF := -DDHL_KEY_HEADER='"$(abspath $(KEY_H))"'
endif

# The session watchdog: shipping (the schema's watchdog_periods) or test (its test_watchdog_periods,
# for tests that are not about the watchdog); both are generated into dhl_robot.h, none is written here.
WATCHDOG ?= shipping
ifeq ($(WATCHDOG),test)
WD_DEF := -DDHL_TEST_WATCHDOG
else ifneq ($(WATCHDOG),shipping)
$(error WATCHDOG=$(WATCHDOG): use WATCHDOG=shipping (the default) or WATCHDOG=test)
endif

# Options that change what is compiled are recorded in $(O)/options: a build into the same folder
# with other options rebuilds everything instead of keeping objects made with the old ones.
OPTS := $(O)/options
OPT_TEXT := KEY=$(KEY) POLICY=$(POLICY) WATCHDOG=$(WATCHDOG)
$(shell mkdir -p $(O) && (test -f $(OPTS) && test "$$(cat $(OPTS))" = "$(OPT_TEXT)" || echo "$(OPT_TEXT)" > $(OPTS)))

# The exported policy step: make POLICY=<dir with dhl_policy.h/.c from `dhlearn export --target c`>
ifneq ($(POLICY),)
POLICY_SRC := $(abspath $(POLICY))/dhl_policy.c app/policy_selftest.c
POLICY_DEF := -DDHL_HAVE_POLICY -I$(abspath $(POLICY)) -Iapp
endif

# ------------------------------------------------------------------ MPS2 AN386 (QEMU)
AN386 := $(O)/mps2_an386
AN386_SRC := $(CORE_SRC) core/dhl_config.c app/main.c app/boot.c board/mps2_an386/startup.c board/mps2_an386/board.c $(POLICY_SRC)
CPU := -mcpu=cortex-m4 -mthumb -mfloat-abi=hard -mfpu=fpv4-sp-d16
ARM_CFLAGS := $(WARN) $(KEY_DEF) $(POLICY_DEF) $(WD_DEF) $(CPU) -Os -g -ffunction-sections -fdata-sections -fno-common $(INC) -Iboard/mps2_an386
ARM_LDFLAGS := $(CPU) -T board/mps2_an386/link.ld -nostartfiles --specs=nano.specs -Wl,--gc-sections -lm \
               -Wl,-Map=$(AN386)/dhl_fw.map -Wl,--print-memory-usage

# ------------------------------------------------------------------ STM32F405/F407 (real boards; QEMU netduinoplus2)
F4 := $(O)/stm32f4
F4_SRC := $(CORE_SRC) core/dhl_config.c app/main.c app/boot.c board/stm32f4/startup.c board/stm32f4/board.c $(POLICY_SRC)
F4_CFLAGS := $(WARN) $(KEY_DEF) $(POLICY_DEF) $(WD_DEF) $(CPU) -Os -g -ffunction-sections -fdata-sections -fno-common $(INC) -Iboard/stm32f4
F4_LDFLAGS := $(CPU) -T board/stm32f4/link.ld -nostartfiles --specs=nano.specs -Wl,--gc-sections -lm -Wl,-Map=$(F4)/dhl_fw.map

.PHONY: all host check size clean stm32f4
all: $(AN386)/dhl_fw.elf $(F4)/dhl_fw.elf size

stm32f4: $(F4)/dhl_fw.elf $(F4)/dhl_fw.bin

$(F4)/dhl_fw.elf: $(F4_SRC) $(wildcard core/*.h app/*.h board/*.h board/*/*.h) $(GEN_H) $(KEY_H) $(OPTS) board/stm32f4/link.ld Makefile
	@mkdir -p $(F4)
	$(CROSS)gcc $(F4_CFLAGS) $(F4_SRC) $(F4_LDFLAGS) -o $@

$(F4)/dhl_fw.bin: $(F4)/dhl_fw.elf
	$(CROSS)objcopy -O binary $< $@

$(AN386)/dhl_fw.elf: $(AN386_SRC) $(wildcard core/*.h app/*.h board/*.h board/*/*.h) $(GEN_H) $(KEY_H) $(OPTS) board/mps2_an386/link.ld Makefile
	@mkdir -p $(AN386)
	$(CROSS)gcc $(ARM_CFLAGS) $(AN386_SRC) $(ARM_LDFLAGS) -o $@

size: $(AN386)/dhl_fw.elf $(F4)/dhl_fw.elf
	@$(CROSS)size $(F4)/dhl_fw.elf | awk 'NR==2{printf "stm32f4: flash %d B, RAM %d B\n", $$1+$$2, $$2+$$3}'
	@$(CROSS)size $< | awk 'NR==1{print} NR==2{print; printf "flash %d B (text+data), RAM %d B (data+bss, stack included)\n", $$1+$$2, $$2+$$3}'

$(KEY_H): $(KEY)
	@mkdir -p $(dir $@)
	@k=$$(tr -d ' \n\r\t' < $(KEY)); case "$$k" in *[!0-9a-fA-F]*|"") echo "$(KEY): not hex" >&2; exit 1;; esac; \
	  printf '#define DHL_KEY_BYTES {%s}\n' "$$(echo $$k | sed 's/../0x&,/g')" > $@

# ------------------------------------------------------------------ host build of the core
HOST := $(O)/host
SAN := -fsanitize=address,undefined -fno-sanitize-recover=all -fno-omit-frame-pointer
HOST_CFLAGS := $(WARN) $(KEY_DEF) $(WD_DEF) -O1 -g $(SAN) $(INC)
HOST_BINS := $(HOST)/dhl_test $(HOST)/dhl_fuzz $(HOST)/dhl_driver $(HOST)/dhl_boot_test

host: $(HOST_BINS)

$(HOST)/%: host/%.c $(CORE_SRC) core/dhl_config.c $(wildcard core/*.h host/*.h) $(GEN_H) $(KEY_H) $(OPTS) Makefile
	@mkdir -p $(HOST)
	$(HOSTCC) $(HOST_CFLAGS) -Ihost $< $(CORE_SRC) core/dhl_config.c -lm -o $@

# the boot (app/boot.c) through the host board stub (host/board_host.c): the reset-cause path
BOOT_TEST_SRC := host/dhl_boot_test.c host/board_host.c app/boot.c $(CORE_SRC) core/dhl_config.c
$(HOST)/dhl_boot_test: $(BOOT_TEST_SRC) $(wildcard core/*.h host/*.h app/*.h board/*.h board/*/*.h) $(GEN_H) $(KEY_H) $(OPTS) Makefile
	@mkdir -p $(HOST)
	$(HOSTCC) $(HOST_CFLAGS) -Ihost -Iapp $(BOOT_TEST_SRC) -lm -o $@

check: host
	$(HOST)/dhl_test
	$(HOST)/dhl_boot_test
	$(HOST)/dhl_fuzz 20000 1

clean:
	rm -rf $(O)
