/* Loader for protocol/vectors/frames.vec, the test vectors shared with the Python implementation. */
#ifndef VECTORS_H
#define VECTORS_H

#include <stdint.h>

#define VEC_BYTES 512
#define VEC_FIELDS 48

struct vec {
    char name[64];
    uint8_t wire[VEC_BYTES]; uint32_t wire_len;
    char expect[16];
    int seq, msg_id;                 /* -1 when absent */
    char msg[32];
    int nfields;
    char field_name[VEC_FIELDS][32];
    uint32_t field_value[VEC_FIELDS];
    uint8_t reply[VEC_BYTES]; uint32_t reply_len;
    char error[32]; int error_field;
    uint8_t raw[VEC_BYTES]; uint32_t raw_len;
    uint8_t encoded[VEC_BYTES]; uint32_t encoded_len;
    uint8_t crc_input[VEC_BYTES]; uint32_t crc_input_len;
    int crc;                         /* -1 when absent */
    int frames, errors;              /* -1 when absent */
};

/* Load every vector of $VECTORS_DIR/frames.vec (default ../protocol/vectors); returns the count, or -1. */
int vectors_load(struct vec *out, int max);

#endif
