#include "protocol.h"

void proto_init(const proto_params_t *p, proto_state_t *s)
{
    (void)p;
    s->n = 0;
    s->overflow = 0;
    s->accepted = 0;
    s->rejected = 0;
}

/* COBS-decode src[0..n) into dst; returns the decoded length or -1 */
static int cobs_decode(const uint8_t *src, size_t n, uint8_t *dst, size_t cap)
{
    size_t i = 0, o = 0;
    while (i < n) {
        uint8_t code = src[i++];
        if (code == 0) return -1;
        for (uint8_t k = 1; k < code; k++) {
            if (i >= n || o >= cap) return -1;
            dst[o++] = src[i++];
        }
        if (code != 0xFF && i < n) {
            if (o >= cap) return -1;
            dst[o++] = 0;
        }
    }
    return (int)o;
}

static int check(const proto_params_t *p, proto_state_t *s, proto_frame_t *f)
{
    uint8_t raw[JAXAUV_MAX_FRAME];
    int n = cobs_decode(s->buf, s->n, raw, sizeof raw);
    if (n < (int)(JAXAUV_HEADER_SIZE + JAXAUV_CRC_SIZE)) return 0;
    if (raw[0] != p->version) return 0;
    uint8_t len, extra;
    if (!jaxauv_msg_info(raw[1], &len, &extra)) return 0;
    if (raw[4] != len || n != (int)(JAXAUV_HEADER_SIZE + len + JAXAUV_CRC_SIZE)) return 0;
    uint16_t crc = jaxauv_crc16(jaxauv_crc16(0xFFFFu, &extra, 1), raw, JAXAUV_HEADER_SIZE + len);
    if (crc != jaxauv_get_u16(raw + JAXAUV_HEADER_SIZE + len)) return 0;
    f->msg_id = raw[1];
    f->seq = jaxauv_get_u16(raw + 2);
    f->len = len;
    memcpy(f->payload, raw + JAXAUV_HEADER_SIZE, len);
    return 1;
}

int proto_step(const proto_params_t *p, proto_state_t *s, const uint8_t *byte, proto_frame_t *frame)
{
    if (*byte != 0) {
        if (s->n < sizeof s->buf) s->buf[s->n++] = *byte;
        else s->overflow = 1;
        return 0;
    }
    int ok = 0;
    if (s->n > 0 || s->overflow) {
        ok = !s->overflow && check(p, s, frame);
        if (ok) s->accepted++;
        else s->rejected++;
    }
    s->n = 0;
    s->overflow = 0;
    return ok;
}

size_t proto_encode(uint8_t msg_id, uint16_t seq, const uint8_t *payload, uint8_t len, uint8_t *out)
{
    uint8_t raw[JAXAUV_MAX_FRAME];
    uint8_t elen, extra = 0;
    if (!jaxauv_msg_info(msg_id, &elen, &extra)) return 0;
    raw[0] = JAXAUV_PROTOCOL_VERSION;
    raw[1] = msg_id;
    jaxauv_put_u16(raw + 2, seq);
    raw[4] = len;
    memcpy(raw + JAXAUV_HEADER_SIZE, payload, len);
    uint16_t crc = jaxauv_crc16(jaxauv_crc16(0xFFFFu, &extra, 1), raw, JAXAUV_HEADER_SIZE + len);
    jaxauv_put_u16(raw + JAXAUV_HEADER_SIZE + len, crc);
    size_t n = JAXAUV_HEADER_SIZE + len + JAXAUV_CRC_SIZE;
    /* COBS encode */
    size_t o = 1, code_at = 0;
    uint8_t code = 1;
    for (size_t i = 0; i < n; i++) {
        if (raw[i] == 0) {
            out[code_at] = code;
            code_at = o++;
            code = 1;
        } else {
            out[o++] = raw[i];
            if (++code == 0xFF) {
                out[code_at] = code;
                code_at = o++;
                code = 1;
            }
        }
    }
    out[code_at] = code;
    out[o++] = 0;
    return o;
}
