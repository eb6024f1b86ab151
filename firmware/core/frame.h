/* Host-link frames: [seq][msg id][payload][crc16 LE], COBS-encoded and ended by one 0x00 byte. */
#ifndef FRAME_H
#define FRAME_H

#include <stdint.h>
#include "cobs.h"
#include "proto_gen.h"

#define FRAME_HEADER 2
#define FRAME_CRC 2
#define FRAME_MIN (FRAME_HEADER + FRAME_CRC)
#define FRAME_MAX (FRAME_HEADER + PROTO_MAX_PAYLOAD + FRAME_CRC)
/* Longest frame on the wire, COBS overhead and the delimiter included. */
#define FRAME_WIRE_MAX (COBS_MAX_ENCODED(FRAME_MAX) + 1)

enum frame_result {
    FRAME_NONE = 0,   /* no complete frame yet (or an empty one, which is ignored) */
    FRAME_READY,      /* rx->frame holds a frame with a good CRC */
    FRAME_BAD,        /* COBS error, too short or too long */
    FRAME_BAD_CRC,
};

/* Receiver state: bytes since the last delimiter. */
struct frame_rx {
    uint8_t buf[FRAME_WIRE_MAX - 1]; /* an encoded frame without its delimiter */
    uint8_t len;
    uint8_t overflow;
    uint8_t frame[FRAME_MAX]; /* the decoded frame when FRAME_READY */
    uint8_t frame_len;
};

void frame_rx_init(struct frame_rx *rx);

/* Feed one received byte; returns what, if anything, it completed. */
enum frame_result frame_rx_byte(struct frame_rx *rx, uint8_t byte);

/* Build the wire form of a frame into wire (FRAME_WIRE_MAX bytes); returns its length, delimiter included. */
uint8_t frame_encode(uint8_t seq, uint8_t msg_id, const uint8_t *payload, uint8_t payload_len, uint8_t *wire);

#endif
