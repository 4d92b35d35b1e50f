// The Due's implementation of hardware/firmware/hal.h, plus its two Arduino-side entry points.
#pragma once

void hal_due_begin();
void hal_due_service();
