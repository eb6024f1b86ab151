/* Table-driven packing, unpacking and range checking of message payloads (layouts from proto_gen.c). */
#ifndef PROTO_H
#define PROTO_H

#include <stdint.h>
#include "proto_gen.h"

#define PROTO_NO_FIELD 0xFF

/* Index of the message with this id in proto_msgs, or -1. */
int8_t proto_find(uint8_t msg_id);
uint8_t proto_kind(int8_t idx);
uint8_t proto_length(int8_t idx);
uint8_t proto_nfields(int8_t idx);

/* Unpack payload into values[] (PROTO_MAX_FIELDS room).
 * Returns ERROR_NONE, ERROR_BAD_LENGTH, or ERROR_RANGE with *bad_field set to the offending field's index. */
uint8_t proto_unpack(int8_t idx, const uint8_t *payload, uint8_t len, uint32_t *values, uint8_t *bad_field);

/* Pack values[] into payload; returns the payload length. */
uint8_t proto_pack(int8_t idx, const uint32_t *values, uint8_t *payload);

#endif
