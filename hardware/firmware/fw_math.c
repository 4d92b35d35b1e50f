#include "fw_math.h"
#include <math.h>

/* one out-of-line sqrt: sqrtss on x86, newlib's correctly rounded soft sqrtf on the M3 */
float fw_sqrtf(float x) { return sqrtf(x); }
