/* What the firmware needs from a board: the Arduino Due sketch and the QEMU mps2-an385 image
 * implement these; the core (pid, controller, estimator, failsafe, gains_store, protocol) needs none. */
#ifndef FW_HAL_H
#define FW_HAL_H

#include <stdint.h>

uint32_t hal_millis(void);                          /* monotonic milliseconds since boot */
int hal_serial_read(uint8_t *buf, int max);         /* non-blocking: bytes read, 0 when none */
void hal_serial_write(const uint8_t *buf, int n);   /* blocking until queued */
void hal_pumps(const float duty[7]);                /* duty per pump in [0, 1]; all 0 is off */
/* latest BNO055 sample; returns 1 when it is fresh (read since the last call), 0 when stale or absent */
int hal_imu_read(float attitude[3], float rates[3], float accel[3], uint8_t *calibration);
/* latest sonar ranges [mm] (JAXAUV_NO_ECHO for none); returns 0 when the board has no sonars */
int hal_sonar_read(uint16_t range_mm[3]);
int hal_flash_read(uint8_t *block, uint32_t n);     /* 1 when a block was read */
int hal_flash_write(const uint8_t *block, uint32_t n); /* 1 on success */
void hal_watchdog_kick(void);

#endif
