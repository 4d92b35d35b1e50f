/* The firmware's loop on the HAL: link, failsafe, estimator and controller. */
#ifndef FW_APP_H
#define FW_APP_H

#include <stdint.h>

#define FW_FIRMWARE_VERSION 1u
#define FW_PERIOD_MS 100u

void app_init(void);
/* call as often as possible: reads the serial port, runs a control period when one is due */
void app_poll(void);

#endif
