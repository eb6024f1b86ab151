/* COBS encoder and decoder (Cheshire & Baker 1999), in place-safe form for small frames. */
#include "cobs.h"

uint16_t cobs_encode(const uint8_t *src, uint16_t len, uint8_t *dst)
{
    uint16_t code_at = 0, out = 1;
    uint8_t code = 1;
    for (uint16_t i = 0; i < len; i++) {
        if (src[i] == 0) {
            dst[code_at] = code;
            code_at = out++;
            code = 1;
        } else {
            dst[out++] = src[i];
            if (++code == 0xFF) {
                dst[code_at] = code;
                code_at = out++;
                code = 1;
            }
        }
    }
    dst[code_at] = code;
    return out;
}

int16_t cobs_decode(const uint8_t *src, uint16_t len, uint8_t *dst)
{
    uint16_t in = 0, out = 0;
    while (in < len) {
        uint8_t code = src[in++];
        if (code == 0 || in + code - 1 > len)
            return -1;
        for (uint8_t k = 1; k < code; k++) {
            if (src[in] == 0)
                return -1;
            dst[out++] = src[in++];
        }
        /* A code below 0xFF stands for a zero, except at the very end of the frame. */
        if (code != 0xFF && in < len)
            dst[out++] = 0;
    }
    return (int16_t)out;
}
