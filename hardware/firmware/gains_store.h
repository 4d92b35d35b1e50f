/* The gains store: a flash block of magic, version, the GAINS_SET payload and a CRC.
 * A missing or damaged block gives the compiled-in defaults (a firmware upload erases the flash). */
#ifndef FW_GAINS_STORE_H
#define FW_GAINS_STORE_H

#include <stdint.h>

#include "controller.h"
#include "jaxauv_protocol.h"

#define GS_MAGIC 0x4A584753u /* "SGXJ" */
/* 3: the GAINS_SET payload of protocol 3 (the command low-pass, then the rate axes); a block of another
 * version is refused (the compiled-in defaults are used, saved = 0), never migrated */
#define GS_VERSION 3u
#define GS_BLOCK_SIZE (4u + 2u + JAXAUV_MSG_GAINS_SET_LEN + 2u)

typedef struct {
    jaxauv_gains_set_t defaults; /* compiled-in gains */
    uint8_t rate_axes_allowed;   /* RATE_AXIS bits the estimator has rates for (sway and heave: Kalman only) */
} gs_params_t;

typedef struct {
    jaxauv_gains_set_t gains; /* in use */
    uint16_t crc;             /* CRC-16/MCRF4XX of their GAINS_SET payload */
    uint8_t saved;            /* they are the ones in the flash block */
} gs_state_t;

/* from a flash block (NULL or damaged: the defaults) */
void gs_init(const gs_params_t *p, gs_state_t *s, const uint8_t *block);
/* CRC of a gains payload, as GAINS_ACK reports it */
uint16_t gs_crc(const jaxauv_gains_set_t *g);
/* 1 when the gains are finite, N Ts in (0, 2), period and limit > 0, tau in [0, 60] s (all 0 without the
 * command_filter option), the rate axes among p->rate_axes_allowed and only with derivative on measurement */
int gs_valid(const gs_params_t *p, const jaxauv_gains_set_t *g);
/* the flash block for the gains in use */
void gs_encode(const gs_state_t *s, uint8_t block[GS_BLOCK_SIZE]);
/* the gains into the controller's parameters (the switching table and pump limits stay) */
void gs_apply(const jaxauv_gains_set_t *g, ctl_params_t *c);
/* the controller's parameters as a GAINS_SET payload (output_limit: the surge axis's) */
void gs_from_params(const ctl_params_t *c, jaxauv_gains_set_t *g);

#endif
