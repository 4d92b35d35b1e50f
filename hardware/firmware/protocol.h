/* Framing of the Due link: COBS(header | payload | crc16) 0x00, on the generated jaxauv_protocol.h. */
#ifndef FW_PROTOCOL_H
#define FW_PROTOCOL_H

#include <stddef.h>
#include <stdint.h>

#include "jaxauv_protocol.h"

typedef struct {
    uint8_t version; /* JAXAUV_PROTOCOL_VERSION */
} proto_params_t;

typedef struct {
    uint8_t buf[JAXAUV_MAX_ENCODED]; /* bytes of the frame being received, still COBS-encoded */
    uint16_t n;
    uint8_t overflow;  /* the current frame outgrew buf: dropped at its delimiter */
    uint32_t accepted; /* frames decoded and checked */
    uint32_t rejected; /* COBS, length, version, unknown id or CRC */
} proto_state_t;

typedef struct {
    uint8_t msg_id;
    uint16_t seq;
    uint8_t len;
    uint8_t payload[JAXAUV_MAX_PAYLOAD];
} proto_frame_t;

void proto_init(const proto_params_t *p, proto_state_t *s);
/* feed one received byte; returns 1 (and fills *frame) when it completes a valid frame */
int proto_step(const proto_params_t *p, proto_state_t *s, const uint8_t *byte, proto_frame_t *frame);
/* one whole encoded frame with its delimiter into out (JAXAUV_MAX_ENCODED bytes); returns its length */
/* CRC-16/MCRF4XX of data, continuing from crc (the same as jaxauv_crc16) */
uint16_t proto_crc16(uint16_t crc, const uint8_t *data, size_t n);
size_t proto_encode(uint8_t msg_id, uint16_t seq, const uint8_t *payload, uint8_t len, uint8_t *out);

#endif
