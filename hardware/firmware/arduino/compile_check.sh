#!/bin/bash
# Compile and link the jaxauv_due sketch without the Arduino IDE, with the SAM core's platform.txt and
# boards.txt flags for arduino_due_x (Native USB Port), from plain checkouts of the core and the
# libraries (not part of this repository, not run in CI):
#   hardware/firmware/arduino/compile_check.sh OUT CORE BNO055 SENSOR BUSIO DUEFLASH
# CORE: arduino/ArduinoCore-sam; BNO055: adafruit/Adafruit_BNO055; SENSOR: adafruit/Adafruit_Sensor;
# BUSIO: adafruit/Adafruit_BusIO; DUEFLASH: sebnil/DueFlashStorage.  OUT gets the objects, the core's
# archive and jaxauv_due.elf; prints the sizes.  W=-Wall adds warnings (the IDE's default is -w);
# OPT=-O3 adds what `--build-property compiler.c.extra_flags=-O3` would.
set -euo pipefail
[ $# -eq 6 ] || { sed -n '2,10p' "$0"; exit 2; }
O=$1 A=$2 BNO=$3 SEN=$4 BUS=$5 DFS=$6
HERE=$(cd "$(dirname "$0")" && pwd)
W=${W:--w} OPT=${OPT:-}
S=$O/sketch/jaxauv_due
rm -rf "$O" && mkdir -p "$O/obj" "$S"
cp "$HERE"/jaxauv_due/*.ino "$HERE"/jaxauv_due/*.cpp "$HERE"/jaxauv_due/*.h "$S"/
make -s -C "$HERE/.." arduino-src ARDUINO_SRC="$S/src"
COMMON=(-mcpu=cortex-m3 -mthumb -DF_CPU=84000000L -DARDUINO=10819 -DARDUINO_SAM_DUE -DARDUINO_ARCH_SAM
  -D__SAM3X8E__ -mthumb -DUSB_VID=0x2341 -DUSB_PID=0x003e -DUSBCON '-DUSB_MANUFACTURER="Arduino LLC"'
  '-DUSB_PRODUCT="Arduino Due"' "-I$A/system/libsam" "-I$A/system/CMSIS/CMSIS/Include/" "-I$A/system/CMSIS/Device/ATMEL/"
  "-I$A/cores/arduino" "-I$A/variants/arduino_due_x" "-I$A/libraries/Wire/src" "-I$A/libraries/SPI/src"
  "-I$SEN" "-I$BNO" "-I$BUS" "-I$DFS/src" "-I$S")
CF=(-c -g -Os $W -std=gnu11 -ffunction-sections -fdata-sections -nostdlib --param max-inline-insns-single=500
  -Dprintf=iprintf $OPT)
XF=(-c -g -Os $W -std=gnu++11 -ffunction-sections -fdata-sections -nostdlib -fno-threadsafe-statics
  --param max-inline-insns-single=500 -fno-rtti -fno-exceptions)
# arduino-cli's sketch preprocessing: Arduino.h first (the sketch needs no generated prototypes)
{ echo '#include <Arduino.h>'; echo '#line 1 "jaxauv_due.ino"'; cat "$S/jaxauv_due.ino"; } > "$O/obj/jaxauv_due.ino.cpp"
compile() {
  local src=$1 obj=$O/obj/$(basename "$1").o
  case $src in
    *.c) arm-none-eabi-gcc "${CF[@]}" "${COMMON[@]}" "$src" -o "$obj" ;;
    *) arm-none-eabi-g++ "${XF[@]}" "${COMMON[@]}" "$src" -o "$obj" ;;
  esac
  echo "$obj"
}
SKETCH=("$O/obj/jaxauv_due.ino.cpp" "$S/hal_due.cpp" "$S"/src/*.c)
LIBS=("$A/libraries/Wire/src/Wire.cpp" "$A/libraries/SPI/src/SPI.cpp" "$SEN"/*.cpp "$BNO"/*.cpp "$BUS"/*.cpp "$DFS"/src/*.cpp)
CORE=("$A"/cores/arduino/*.c "$A"/cores/arduino/*.cpp "$A"/cores/arduino/USB/*.cpp "$A"/cores/arduino/avr/*.c
      "$A/variants/arduino_due_x/variant.cpp")
objs=()
for f in "${SKETCH[@]}" "${LIBS[@]}"; do objs+=("$(compile "$f")"); done
echo "compile: ${#SKETCH[@]} sketch and ${#LIBS[@]} library translation units OK"
core=()
for f in "${CORE[@]}"; do core+=("$(compile "$f")"); done
arm-none-eabi-ar rcs "$O/obj/core.a" "${core[@]}"
echo "compile: ${#CORE[@]} core translation units OK"
# platform.txt's recipe.c.combine.pattern, with the variant's prebuilt libsam
arm-none-eabi-gcc -mcpu=cortex-m3 -mthumb -Os -Wl,--gc-sections "-T$A/variants/arduino_due_x/linker_scripts/gcc/flash.ld" \
  "-Wl,-Map,$O/jaxauv_due.map" -o "$O/jaxauv_due.elf" -Wl,--cref -Wl,--check-sections -Wl,--gc-sections \
  -Wl,--entry=Reset_Handler -Wl,--unresolved-symbols=report-all -Wl,--warn-common -Wl,--warn-section-align \
  -Wl,--no-warn-rwx-segments -Wl,--start-group -u _sbrk -u link -u _close -u _fstat -u _isatty -u _lseek -u _read \
  -u _write -u _exit -u kill -u _getpid "${objs[@]}" "$A/variants/arduino_due_x/libsam_sam3x8e_gcc_rel.a" \
  "$O/obj/core.a" -Wl,--end-group -lm -lgcc
arm-none-eabi-size -A "$O/jaxauv_due.elf" | grep -E '^(\.text|\.relocate|\.bss) '
