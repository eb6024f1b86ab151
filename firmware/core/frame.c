/* Frame receiver (resynchronises at every 0x00) and encoder for the host link. */
#include "frame.h"
#include "crc16.h"

void frame_rx_init(struct frame_rx *rx)
{
    rx->len = 0;
    rx->overflow = 0;
    rx->frame_len = 0;
}

static enum frame_result frame_finish(struct frame_rx *rx)
{
    uint8_t len = rx->len, overflow = rx->overflow;
    rx->len = 0;
    rx->overflow = 0;
    if (overflow)
        return FRAME_BAD;
    if (len == 0)
        return FRAME_NONE; /* back-to-back delimiters: a host may send 0x00 to flush the line */
    int16_t n = cobs_decode(rx->buf, len, rx->frame);
    if (n < FRAME_MIN || n > FRAME_MAX)
        return FRAME_BAD;
    uint16_t want = crc16(rx->frame, (uint16_t)(n - FRAME_CRC));
    uint16_t got = (uint16_t)(rx->frame[n - 2] | (rx->frame[n - 1] << 8));
    if (want != got)
        return FRAME_BAD_CRC;
    rx->frame_len = (uint8_t)n;
    return FRAME_READY;
}

enum frame_result frame_rx_byte(struct frame_rx *rx, uint8_t byte)
{
    if (byte == 0)
        return frame_finish(rx);
    if (rx->len < sizeof(rx->buf))
        rx->buf[rx->len++] = byte;
    else
        rx->overflow = 1; /* keep discarding until the next delimiter */
    return FRAME_NONE;
}

uint8_t frame_encode(uint8_t seq, uint8_t msg_id, const uint8_t *payload, uint8_t payload_len, uint8_t *wire)
{
    uint8_t raw[FRAME_MAX];
    uint8_t n = 0;
    if (payload_len > PROTO_MAX_PAYLOAD)
        payload_len = PROTO_MAX_PAYLOAD;
    raw[n++] = seq;
    raw[n++] = msg_id;
    for (uint8_t i = 0; i < payload_len; i++)
        raw[n++] = payload[i];
    uint16_t crc = crc16(raw, n);
    raw[n++] = (uint8_t)crc;
    raw[n++] = (uint8_t)(crc >> 8);
    uint8_t len = (uint8_t)cobs_encode(raw, n, wire);
    wire[len++] = 0;
    return len;
}
