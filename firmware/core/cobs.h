/* Consistent Overhead Byte Stuffing: removes every 0x00 from a frame so 0x00 can delimit frames. */
#ifndef COBS_H
#define COBS_H

#include <stdint.h>

/* Worst-case encoded size of n bytes (without the 0x00 delimiter). */
#define COBS_MAX_ENCODED(n) ((n) + ((n) / 254) + 1)

/* Encode len bytes of src into dst (COBS_MAX_ENCODED(len) bytes of room); returns the encoded length. */
uint16_t cobs_encode(const uint8_t *src, uint16_t len, uint8_t *dst);

/* Decode len bytes (no delimiter) into dst (len bytes of room, may equal src).
 * Returns the decoded length, or -1 when the input holds a 0x00 or a code points past its end. */
int16_t cobs_decode(const uint8_t *src, uint16_t len, uint8_t *dst);

#endif
