/* Generic payload codec: every layout and range lives in the generated tables, none in code. */
#include "proto.h"

int8_t proto_find(uint8_t msg_id)
{
    for (uint8_t i = 0; i < PROTO_NMSGS; i++)
        if (rom_u8(&proto_msgs[i].id) == msg_id)
            return (int8_t)i;
    return -1;
}

uint8_t proto_kind(int8_t idx) { return rom_u8(&proto_msgs[idx].kind); }
uint8_t proto_length(int8_t idx) { return rom_u8(&proto_msgs[idx].length); }
uint8_t proto_nfields(int8_t idx) { return rom_u8(&proto_msgs[idx].nfields); }

uint8_t proto_unpack(int8_t idx, const uint8_t *payload, uint8_t len, uint32_t *values, uint8_t *bad_field)
{
    *bad_field = PROTO_NO_FIELD;
    if (len != proto_length(idx))
        return ERROR_BAD_LENGTH;
    uint8_t first = rom_u8(&proto_msgs[idx].first_field), n = proto_nfields(idx);
    for (uint8_t f = 0; f < n; f++) {
        const struct proto_field *d = &proto_fields[first + f];
        uint8_t size = rom_u8(&d->size);
        uint32_t v = 0;
        for (uint8_t b = 0; b < size; b++)
            v |= (uint32_t)payload[b] << (8 * b);
        payload += size;
        values[f] = v;
        if (v < rom_u32(&d->min) || v > rom_u32(&d->max)) {
            *bad_field = f;
            return ERROR_RANGE;
        }
    }
    return ERROR_NONE;
}

uint8_t proto_pack(int8_t idx, const uint32_t *values, uint8_t *payload)
{
    uint8_t first = rom_u8(&proto_msgs[idx].first_field), n = proto_nfields(idx), len = 0;
    for (uint8_t f = 0; f < n; f++) {
        uint8_t size = rom_u8(&proto_fields[first + f].size);
        for (uint8_t b = 0; b < size; b++)
            payload[len++] = (uint8_t)(values[f] >> (8 * b));
    }
    return len;
}
