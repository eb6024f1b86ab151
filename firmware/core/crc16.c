/* CRC-16/CCITT-FALSE a byte at a time, by shifts and XORs: no table (512 bytes of RAM it cannot spare), and about
 * a quarter of the cycles of the bit-by-bit loop on the AVR (a sequence digest, 490 bytes, took 3 ms that way). */
#include "crc16.h"

uint16_t crc16_update(uint16_t crc, uint8_t byte)
{
    /* The bitwise loop's eight steps at once: x is what the eight shifts push out of the top; x ^= x >> 4 adds the
     * feedback of its own top nibble; then x times the polynomial (x^12 + x^5 + 1) goes in. Equal to the bitwise
     * loop for every CRC value and byte (firmware test test_crc_equals_the_bitwise_division). */
    uint8_t x = (uint8_t)((crc >> 8) ^ byte);
    x ^= x >> 4;
    return (uint16_t)((crc << 8) ^ ((uint16_t)x << 12) ^ ((uint16_t)x << 5) ^ x);
}

uint16_t crc16(const uint8_t *data, uint16_t len)
{
    uint16_t crc = CRC16_INIT;
    while (len--)
        crc = crc16_update(crc, *data++);
    return crc;
}
