// jaxauv firmware for the Arduino Due: the portable core (hardware/firmware/*.c) on the Due's HAL
// (hal_due.cpp).  The core's sources are copied into src/ by `make -C hardware/firmware arduino-src`;
// see hardware/README.md, section Firmware, for building and flashing.
#include "hal_due.h"

extern "C" {
#include "src/app.h"
}

// the core's weak watchdogSetup() disables the WDT before setup(), and its mode register can be
// written once per reset: an empty one keeps it writable for watchdogEnable() below
void watchdogSetup(void) {}

void setup() {
  hal_due_begin();          // SerialUSB, I2C + BNO055, sonar pins and interrupts, PWM pins
  watchdogEnable(500);      // ms: a hung loop resets the board (which boots disarmed, pumps off)
  app_init();
}

void loop() {
  hal_due_service();        // the I2C read and the next sonar ping, outside the pump-update path
  app_poll();
}
