/* Settings storage in the ATmega2560's 4 KiB EEPROM (update: cells are only written when they change). */
#include <avr/eeprom.h>
#include "port.h"

#define EEPROM_BYTES 4096

uint8_t port_eeprom_read(uint16_t addr, uint8_t *buf, uint16_t len)
{
    if ((uint32_t)addr + len > EEPROM_BYTES)
        return 1;
    eeprom_read_block(buf, (const void *)addr, len);
    return 0;
}

uint8_t port_eeprom_write(uint16_t addr, const uint8_t *buf, uint16_t len)
{
    if ((uint32_t)addr + len > EEPROM_BYTES)
        return 1;
    eeprom_update_block(buf, (void *)addr, len);
    return 0;
}
