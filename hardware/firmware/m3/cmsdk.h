/* The few mps2-an385 registers the QEMU board image uses. */
#ifndef FW_CMSDK_H
#define FW_CMSDK_H

#include <stdint.h>

#define REG(addr) (*(volatile uint32_t *)(addr))
#define UART0_BASE 0x40004000u
#define UART_DATA REG(UART0_BASE + 0x00u)
#define UART_STATE REG(UART0_BASE + 0x04u) /* bit 0 TX full, bit 1 RX full */
#define UART_CTRL REG(UART0_BASE + 0x08u)  /* bit 0 TX enable, bit 1 RX enable */
#define UART_BAUDDIV REG(UART0_BASE + 0x10u)
#define SYST_CSR REG(0xE000E010u)
#define SYST_RVR REG(0xE000E014u)
#define SYST_CVR REG(0xE000E018u)
#define MPS2_SYSCLK_HZ 25000000u

#endif
