/* Stage marks for the instruction bench: m3/bench.c builds the core with FW_PROFILE, and each mark then
 * stores the SysTick count (3 instructions); in every other build a mark is nothing. */
#ifndef FW_PROFILE_H
#define FW_PROFILE_H

#include <stdint.h>

enum {
    FW_MARK_EST_ATTITUDE, /* IMU reading plus the attitude filter */
    FW_MARK_EST_HAMPEL,   /* spike filter of the three sonars */
    FW_MARK_EST_TRIG,     /* sin/cos of the attitude and the rotation's rows */
    FW_MARK_EST_TRIANGULATE,
    FW_MARK_EST_FUSION,   /* the Kalman filter (or the raw fix) */
    FW_MARK_CTL_PID,      /* errors, yaw wrap and the five PIDs */
    FW_MARK_CTL_TABLE,    /* switching table: axis flows squared */
    FW_MARK_CTL_MIX,      /* desaturating mixer */
    FW_MARKS
};

#ifdef FW_PROFILE
extern volatile uint32_t fw_marks[FW_MARKS];
#define FW_MARK(i) (fw_marks[i] = *(volatile uint32_t *)0xE000E018u) /* SysTick's current value */
#else
#define FW_MARK(i) ((void)0)
#endif

#endif
