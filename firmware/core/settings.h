/* Persistent settings: RAM copy, range checks from the table, EEPROM image with a CRC. */
#ifndef SETTINGS_H
#define SETTINGS_H

#include <stdint.h>
#include "proto_gen.h"

/* Load from EEPROM; falls back to the defaults (and returns 1) when the image is missing or corrupt. */
uint8_t settings_load(void);
void settings_defaults(void);
/* Returns ERROR_NONE, ERROR_RANGE (unknown key or value outside the setting's range). */
uint8_t settings_set(uint8_t key, uint32_t value);
uint32_t settings_get(uint8_t key);
/* Returns ERROR_NONE or ERROR_EEPROM when the written image does not read back. */
uint8_t settings_save(void);
/* Count this boot in EEPROM (after the settings image) and return the new count. */
uint16_t settings_count_boot(void);

#endif
