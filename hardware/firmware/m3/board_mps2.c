/* The HAL on QEMU's mps2-an385: CMSDK UART0 as the serial port, SysTick as the millisecond clock.
 * No sensors, pumps or flash: the host provides SENSORS (processor in the loop), duties go back in
 * ACTUATORS, and the gains store lives in RAM (lost at reset, as a firmware upload erases the Due's). */
#include <string.h>

#include "app.h"
#include "cmsdk.h"
#include "hal.h"

static volatile uint32_t ms;
static uint8_t flash_block[128];
static uint32_t flash_len;

void systick_handler(void) { ms++; }

uint32_t hal_millis(void) { return ms; }

int hal_serial_read(uint8_t *buf, int max)
{
    int n = 0;
    while (n < max && (UART_STATE & 2u)) buf[n++] = (uint8_t)UART_DATA;
    return n;
}

void hal_serial_write(const uint8_t *buf, int n)
{
    for (int i = 0; i < n; i++) {
        while (UART_STATE & 1u) {
        }
        UART_DATA = buf[i];
    }
}

void hal_pumps(const float duty[7]) { (void)duty; }

int hal_imu_read(float attitude[3], float rates[3], float accel[3], uint8_t *calibration)
{
    (void)attitude; (void)rates; (void)accel; (void)calibration;
    return 0;
}

int hal_sonar_read(uint16_t range_mm[3])
{
    (void)range_mm;
    return 0; /* no sonars: the Due-alone period never runs here */
}

int hal_flash_read(uint8_t *block, uint32_t n)
{
    if (flash_len != n || n > sizeof flash_block) return 0;
    memcpy(block, flash_block, n);
    return 1;
}

int hal_flash_write(const uint8_t *block, uint32_t n)
{
    if (n > sizeof flash_block) return 0;
    memcpy(flash_block, block, n);
    flash_len = n;
    return 1;
}

void hal_watchdog_kick(void) {}

int main(void)
{
    UART_BAUDDIV = 16u;
    UART_CTRL = 3u;
    SYST_RVR = MPS2_SYSCLK_HZ / 1000u - 1u;
    SYST_CVR = 0u;
    SYST_CSR = 7u; /* processor clock, interrupt, enable */
    app_init();
    for (;;) app_poll();
}
