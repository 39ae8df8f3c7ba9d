# The crawler reference firmware: `make` builds every port whose compiler is installed.
#   build/posix/crawler-fw-posix       the firmware as a Linux process (pty or TCP)
#   build/mps2-an385/crawler-fw.elf    Cortex-M3 image for QEMU's mps2-an385 board
# Both with -std=c99 -Wall -Wextra -pedantic -Werror. Outputs are written under a temporary name
# and renamed, so a firmware/run that starts while another one builds never runs half a file.
# `make size` prints the Cortex-M image's flash and RAM; `make clean` removes build/ (`BUILD=DIR`
# builds elsewhere; `TICK_US=US` another control period, below).

STRICT   := -std=c99 -Wall -Wextra -pedantic -Werror
CORE     := core/fw.c core/osc.c bench/standin.c
INCLUDES := -Iinclude -Icore -Ibench
HEADERS  := $(wildcard include/*.h core/*.h bench/*.h)

CC       ?= cc
ARM_CC   := arm-none-eabi-gcc
ARM_SIZE := arm-none-eabi-size
HAVE_ARM := $(shell command -v $(ARM_CC) >/dev/null 2>&1 && echo yes)

# TICK_US=500|1000|2000: the control period (the spec allows 0.5 to 2 ms; default 1 ms), built
# under build/tick-US unless BUILD is given.
TICK_US   ?=
TICK_DEFS := $(if $(TICK_US),-DCRAWLER_TICK_US=$(TICK_US)u)
BUILD     ?= build$(if $(TICK_US),/tick-$(TICK_US))
POSIX_BIN := $(BUILD)/posix/crawler-fw-posix
ARM_ELF   := $(BUILD)/mps2-an385/crawler-fw.elf
# A Linux process may be stopped by the scheduler for a while: it catches up to 2 s of missed ticks
# (the oscillator and sample clock keep device time) with rings large enough for the burst.
POSIX_DEFS := -DCRAWLER_FAULTS -DCRAWLER_MAX_CATCH_UP_TICKS=2000u -DCRAWLER_TX_RING=65536u -DCRAWLER_RX_RING=4096u
# On QEMU the emulated MCU stops whenever the host's scheduler stops QEMU (tens of ms on a busy
# machine): it catches up to 0.5 s of ticks, with a 2 KiB TX ring. A real MCU needs neither.
MPS2_DEFS := -DCRAWLER_MAX_CATCH_UP_TICKS=500u -DCRAWLER_TX_RING=2048u
ARM_FLAGS := -mcpu=cortex-m3 -mthumb -mfloat-abi=soft -Os -g -ffunction-sections -fdata-sections \
             -fno-common -ffreestanding

.PHONY: all posix mps2-an385 size clean
ifeq ($(HAVE_ARM),yes)
all: posix mps2-an385
else
all: posix
	@echo "note: $(ARM_CC) not found, the mps2-an385 port was not built (Debian: apt-get install gcc-arm-none-eabi libnewlib-arm-none-eabi)"
endif

posix: $(POSIX_BIN)
mps2-an385: $(ARM_ELF)

$(POSIX_BIN): $(CORE) ports/posix/main.c $(HEADERS) Makefile
	@mkdir -p $(dir $@)
	$(CC) $(STRICT) -O2 $(POSIX_DEFS) $(TICK_DEFS) $(INCLUDES) -o $@.$$$$ $(CORE) ports/posix/main.c && mv -f $@.$$$$ $@

$(ARM_ELF): $(CORE) ports/mps2-an385/board.c ports/mps2-an385/startup.c ports/mps2-an385/link.ld $(HEADERS) Makefile
	@mkdir -p $(dir $@)
	$(ARM_CC) $(STRICT) $(ARM_FLAGS) $(MPS2_DEFS) $(TICK_DEFS) $(INCLUDES) -nostartfiles --specs=nano.specs --specs=nosys.specs \
		-T ports/mps2-an385/link.ld -Wl,--gc-sections -Wl,-Map=$(@:.elf=.map) -o $@.$$$$ \
		$(CORE) ports/mps2-an385/board.c ports/mps2-an385/startup.c && mv -f $@.$$$$ $@
	$(ARM_SIZE) $@

size: $(ARM_ELF)
	$(ARM_SIZE) -A $(ARM_ELF)

clean:
	rm -rf $(BUILD)
