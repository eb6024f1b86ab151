/* Constant tables in program memory on AVR (8 KiB of RAM is precious), plain const data elsewhere. */
#ifndef ROM_H
#define ROM_H

#include <stdint.h>

#ifdef __AVR__
#include <avr/pgmspace.h>
#define PROTO_ROM PROGMEM
#define rom_u8(p) pgm_read_byte(p)
#define rom_u32(p) pgm_read_dword(p)
#else
#define PROTO_ROM
#define rom_u8(p) (*(const uint8_t *)(p))
#define rom_u32(p) (*(const uint32_t *)(p))
#endif

#endif
