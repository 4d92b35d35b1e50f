/* The Due's failsafe: boot disarmed; ARM then a fresh stream enables the pumps; no fresh stream
 * message for timeout_ms while armed -> pumps off, latched until the next ARM. */
#ifndef FW_FAILSAFE_H
#define FW_FAILSAFE_H

#include <stdint.h>

enum { FS_EVENT_NONE = 0, FS_EVENT_ARM, FS_EVENT_DISARM, FS_EVENT_STREAM };

typedef struct {
    uint32_t timeout_ms; /* 300: three periods at 10 Hz */
} fs_params_t;

typedef struct {
    uint8_t state;      /* JAXAUV_STATE_* */
    uint8_t cause;      /* JAXAUV_CAUSE_* of the last disarm or failsafe */
    uint8_t mode;       /* JAXAUV_MODE_* given by ARM */
    uint8_t streaming;  /* a fresh stream message arrived since ARM */
    uint8_t have_seq;
    uint16_t last_seq;
    uint32_t last_ms;   /* time of ARM, then of the last fresh stream message [ms] */
} fs_state_t;

typedef struct {
    uint32_t now_ms;
    uint8_t event; /* FS_EVENT_* */
    uint8_t mode;  /* with FS_EVENT_ARM */
    uint16_t seq;  /* with FS_EVENT_STREAM */
} fs_in_t;

typedef struct {
    uint8_t pumps_enabled;
    uint8_t fresh;   /* the stream message was accepted (newer seq, while armed) */
    uint8_t changed; /* state or cause changed in this step */
} fs_out_t;

void fs_init(const fs_params_t *p, fs_state_t *s);
void fs_step(const fs_params_t *p, fs_state_t *s, const fs_in_t *in, fs_out_t *out);

#endif
