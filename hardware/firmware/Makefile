# Portable C11 firmware core: host build (golden replay) and Cortex-M3 builds (QEMU mps2-an385).
#   make test-golden GOLDEN=DIR     replay DIR/golden.bin on the host build
#   make m3                         board image for mps2-an385, prints text/data/bss
#   make m3-golden GOLDEN=DIR       replay DIR/golden.bin on the M3 build under QEMU
#   make m3-bench GOLDEN=DIR        instructions per control step on the M3 build (QEMU -icount)
#   make sincos-sweep               the unpacked sincos against the float one on 7.1e8 arguments (host)
# GAINS_DIR=DIR builds the board image with DIR/jaxauv_gains.h (jaxauv export-c) instead of generated/
CC ?= cc
ARM_CC ?= arm-none-eabi-gcc
ARM_SIZE ?= arm-none-eabi-size
QEMU ?= qemu-system-arm
BUILD ?= build
GAINS_DIR ?= generated
WARN = -std=c11 -Wall -Wextra -Werror -Wdouble-promotion -Wconversion -Wno-sign-conversion
FPFLAGS = -ffp-contract=off -fno-math-errno -fno-fast-math
INC = -I$(GAINS_DIR) -I. -Iinclude -Itest
CFLAGS_HOST = $(WARN) $(FPFLAGS) -O2 $(INC)
M3_FLAGS = -mcpu=cortex-m3 -mthumb -mfloat-abi=soft
# -O3 (not -Os): 7.5 % fewer instructions per control step for 16 KB more flash (43.5 KB of the 64 KB budget)
# (make m3-bench M3_OPT=-Os|-O2|-O3, make m3)
M3_OPT ?= -O3
# M3_RAMFUNC=1: the step's functions in SRAM (.ramfunc, copied at reset), as the Due build always has them
# (make m3-golden|m3-bench M3_RAMFUNC=1 BUILD=another-dir)
M3_RAMFUNC ?=
CFLAGS_M3 = $(WARN) $(FPFLAGS) $(M3_FLAGS) $(M3_OPT) $(if $(M3_RAMFUNC),-DFW_RAMFUNC_SECTION) -ffunction-sections -fdata-sections -ffreestanding \
            $(INC) -Im3
LDFLAGS_M3 = $(M3_FLAGS) -nostartfiles -specs=nano.specs -specs=nosys.specs -Wl,--gc-sections -Tm3/mps2_an385.ld

CORE = fw_math.c pid.c controller.c estimator.c
APP_SRC = $(CORE) failsafe.c gains_store.c protocol.c app.c
BOARD_SRC = $(APP_SRC) m3/startup.c m3/board_mps2.c
HEADERS = $(wildcard *.h include/*.h test/*.h m3/*.h) $(GAINS_DIR)/jaxauv_gains.h
GOLDEN_SRC = $(CORE) test/golden_replay.c test/golden_params.c

.PHONY: all host unit sincos-sweep test-golden m3 m3-golden m3-bench arduino-src clean
all: host

$(BUILD)/m3/jaxauv_mps2.elf: $(BOARD_SRC) m3/mps2_an385.ld $(HEADERS)
	@mkdir -p $(dir $@)
	$(ARM_CC) $(CFLAGS_M3) $(LDFLAGS_M3) -Wl,-Map=$(BUILD)/m3/jaxauv_mps2.map -o $@ $(BOARD_SRC) -lm

# text/data/bss of the board image (flash = text + data, RAM = data + bss)
m3: $(BUILD)/m3/jaxauv_mps2.elf
	$(ARM_SIZE) $<

# the bench's core carries the stage marks of fw_profile.h (3 instructions each, 8 per step)
$(BUILD)/m3/bench.elf: $(CORE) protocol.c test/golden_params.c m3/bench.c m3/semihost.c m3/startup.c m3/mps2_an385.ld $(HEADERS)
	@mkdir -p $(dir $@)
	$(ARM_CC) $(CFLAGS_M3) -DFW_PROFILE $(LDFLAGS_M3) -o $@ $(CORE) protocol.c test/golden_params.c m3/bench.c m3/semihost.c m3/startup.c -lm

m3-bench: $(BUILD)/m3/bench.elf
	@test -n "$(GOLDEN)" || { echo "make m3-bench GOLDEN=DIR (a jaxauv export-c directory)"; exit 2; }
	@# semihosting writes to QEMU's stderr: to stdout here, like the host build
	timeout 300 $(QEMU) -M mps2-an385 -nographic -monitor none -serial none -icount shift=0 \
	    -semihosting-config enable=on,target=native,arg=$(GOLDEN)/golden.bin -kernel $< 2>&1

host: $(BUILD)/host/golden_replay

$(BUILD)/host/golden_replay: $(GOLDEN_SRC) test/golden_io_host.c $(HEADERS)
	@mkdir -p $(dir $@)
	$(CC) $(CFLAGS_HOST) -o $@ $(GOLDEN_SRC) test/golden_io_host.c -lm

$(BUILD)/host/unit_tests: $(APP_SRC:app.c=) test/unit_tests.c $(HEADERS)
	@mkdir -p $(dir $@)
	$(CC) $(CFLAGS_HOST) -DFW_UNIT_TESTS -o $@ $(CORE) failsafe.c gains_store.c protocol.c test/unit_tests.c -lm

unit: $(BUILD)/host/unit_tests
	$(BUILD)/host/unit_tests

# not in the tests (minutes): the unpacked sincos polynomials on 7.1e8 arguments against the float ones
$(BUILD)/host/sincos_sweep: fw_math.c test/sincos_sweep.c $(HEADERS)
	@mkdir -p $(dir $@)
	$(CC) $(CFLAGS_HOST) -o $@ fw_math.c test/sincos_sweep.c -lm

sincos-sweep: $(BUILD)/host/sincos_sweep
	$(BUILD)/host/sincos_sweep

test-golden: $(BUILD)/host/golden_replay
	@test -n "$(GOLDEN)" || { echo "make test-golden GOLDEN=DIR (a jaxauv export-c directory)"; exit 2; }
	$(BUILD)/host/golden_replay $(GOLDEN)/golden.bin

$(BUILD)/m3/golden.elf: $(GOLDEN_SRC) m3/startup.c m3/semihost.c m3/mps2_an385.ld $(HEADERS)
	@mkdir -p $(dir $@)
	$(ARM_CC) $(CFLAGS_M3) $(LDFLAGS_M3) -o $@ $(GOLDEN_SRC) m3/startup.c m3/semihost.c -lm

m3-golden: $(BUILD)/m3/golden.elf
	@test -n "$(GOLDEN)" || { echo "make m3-golden GOLDEN=DIR (a jaxauv export-c directory)"; exit 2; }
	@# semihosting writes to QEMU's stderr: to stdout here, like the host build
	timeout 300 $(QEMU) -M mps2-an385 -nographic -monitor none -serial none \
	    -semihosting-config enable=on,target=native,arg=$(GOLDEN)/golden.bin -kernel $< 2>&1

# the core's sources beside the Arduino sketch (arduino-cli compiles a sketch's src/ folder)
ARDUINO_SRC = arduino/jaxauv_due/src
arduino-src:
	@mkdir -p $(ARDUINO_SRC)
	cp $(APP_SRC) fw_math.h fw_profile.h pid.h controller.h estimator.h failsafe.h gains_store.h protocol.h hal.h app.h \
	    include/jaxauv_protocol.h $(GAINS_DIR)/jaxauv_gains.h $(ARDUINO_SRC)/

clean:
	rm -rf $(BUILD) $(ARDUINO_SRC)
