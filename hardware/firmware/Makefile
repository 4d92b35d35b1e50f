# Portable C11 firmware core: host build (golden replay) and Cortex-M3 builds (QEMU mps2-an385).
#   make test-golden GOLDEN=DIR     replay DIR/golden.bin on the host build
#   make m3                         board image for mps2-an385, prints text/data/bss
#   make m3-golden GOLDEN=DIR       replay DIR/golden.bin on the M3 build under QEMU
CC ?= cc
ARM_CC ?= arm-none-eabi-gcc
ARM_SIZE ?= arm-none-eabi-size
QEMU ?= qemu-system-arm
BUILD ?= build
WARN = -std=c11 -Wall -Wextra -Werror -Wdouble-promotion -Wconversion -Wno-sign-conversion
FPFLAGS = -ffp-contract=off -fno-math-errno -fno-fast-math
CFLAGS_HOST = $(WARN) $(FPFLAGS) -O2 -I. -Itest -Igenerated
M3_FLAGS = -mcpu=cortex-m3 -mthumb -mfloat-abi=soft
CFLAGS_M3 = $(WARN) $(FPFLAGS) $(M3_FLAGS) -Os -ffunction-sections -fdata-sections -ffreestanding \
            -I. -Itest -Igenerated -Im3
LDFLAGS_M3 = $(M3_FLAGS) -nostartfiles -specs=nano.specs -specs=nosys.specs -Wl,--gc-sections -Tm3/mps2_an385.ld

CORE = fw_math.c pid.c controller.c estimator.c
APP_SRC = $(CORE) failsafe.c gains_store.c protocol.c app.c
GOLDEN_SRC = $(CORE) test/golden_replay.c

.PHONY: all host test-golden m3 m3-golden clean
all: host

host: $(BUILD)/host/golden_replay

$(BUILD)/host/golden_replay: $(GOLDEN_SRC) test/golden_io_host.c $(wildcard *.h test/*.h)
	@mkdir -p $(dir $@)
	$(CC) $(CFLAGS_HOST) -o $@ $(GOLDEN_SRC) test/golden_io_host.c -lm

test-golden: $(BUILD)/host/golden_replay
	@test -n "$(GOLDEN)" || { echo "make test-golden GOLDEN=DIR (a jaxauv export-c directory)"; exit 2; }
	$(BUILD)/host/golden_replay $(GOLDEN)/golden.bin

$(BUILD)/m3/golden.elf: $(GOLDEN_SRC) m3/startup.c m3/semihost.c m3/mps2_an385.ld $(wildcard *.h test/*.h m3/*.h)
	@mkdir -p $(dir $@)
	$(ARM_CC) $(CFLAGS_M3) $(LDFLAGS_M3) -o $@ $(GOLDEN_SRC) m3/startup.c m3/semihost.c -lm

m3-golden: $(BUILD)/m3/golden.elf
	@test -n "$(GOLDEN)" || { echo "make m3-golden GOLDEN=DIR (a jaxauv export-c directory)"; exit 2; }
	timeout 300 $(QEMU) -M mps2-an385 -nographic -monitor none -serial none \
	    -semihosting-config enable=on,target=native,arg=$(GOLDEN)/golden.bin -kernel $<

clean:
	rm -rf $(BUILD)
