/* Settings in RAM and EEPROM. Image: magic, count, values (u32 LE), CRC-16 over all of it. */
#include "settings.h"
#include "crc16.h"
#include "port.h"

#define SETTINGS_MAGIC 0xD0
#define SETTINGS_ADDR 0
#define IMAGE_LEN (2 + 4 * SETTING_COUNT + 2)
#define BOOT_ADDR 64 /* boot counter: u16 and its complement */

static uint32_t values[SETTING_COUNT];

static int8_t slot(uint8_t key)
{
    for (uint8_t i = 0; i < SETTING_COUNT; i++)
        if (rom_u8(&setting_descs[i].key) == key)
            return (int8_t)i;
    return -1;
}

static uint8_t in_range(uint8_t i, uint32_t v)
{
    return v >= rom_u32(&setting_descs[i].min) && v <= rom_u32(&setting_descs[i].max);
}

void settings_defaults(void)
{
    for (uint8_t i = 0; i < SETTING_COUNT; i++)
        values[i] = rom_u32(&setting_descs[i].def);
}

uint8_t settings_set(uint8_t key, uint32_t value)
{
    int8_t i = slot(key);
    if (i < 0 || !in_range((uint8_t)i, value))
        return ERROR_RANGE;
    values[i] = value;
    return ERROR_NONE;
}

uint32_t settings_get(uint8_t key)
{
    int8_t i = slot(key);
    return i < 0 ? 0 : values[i];
}

static void image_build(uint8_t *img)
{
    uint8_t n = 0;
    img[n++] = SETTINGS_MAGIC;
    img[n++] = SETTING_COUNT;
    for (uint8_t i = 0; i < SETTING_COUNT; i++)
        for (uint8_t b = 0; b < 4; b++)
            img[n++] = (uint8_t)(values[i] >> (8 * b));
    uint16_t crc = crc16(img, n);
    img[n++] = (uint8_t)crc;
    img[n++] = (uint8_t)(crc >> 8);
}

uint8_t settings_load(void)
{
    uint8_t img[IMAGE_LEN];
    settings_defaults();
    if (port_eeprom_read(SETTINGS_ADDR, img, IMAGE_LEN) != 0)
        return 1;
    uint16_t crc = crc16(img, IMAGE_LEN - 2);
    if (img[0] != SETTINGS_MAGIC || img[1] != SETTING_COUNT ||
        crc != (uint16_t)(img[IMAGE_LEN - 2] | (img[IMAGE_LEN - 1] << 8)))
        return 1;
    uint32_t loaded[SETTING_COUNT];
    for (uint8_t i = 0; i < SETTING_COUNT; i++) {
        const uint8_t *p = &img[2 + 4 * i];
        loaded[i] = (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) | ((uint32_t)p[3] << 24);
        if (!in_range(i, loaded[i]))
            return 1; /* a valid CRC over an out-of-range value: an older table; keep the defaults */
    }
    for (uint8_t i = 0; i < SETTING_COUNT; i++)
        values[i] = loaded[i];
    return 0;
}

uint8_t settings_save(void)
{
    uint8_t img[IMAGE_LEN], back[IMAGE_LEN];
    image_build(img);
    if (port_eeprom_write(SETTINGS_ADDR, img, IMAGE_LEN) != 0 ||
        port_eeprom_read(SETTINGS_ADDR, back, IMAGE_LEN) != 0)
        return ERROR_EEPROM;
    for (uint8_t i = 0; i < IMAGE_LEN; i++)
        if (img[i] != back[i])
            return ERROR_EEPROM;
    return ERROR_NONE;
}

uint16_t settings_count_boot(void)
{
    uint8_t b[4];
    uint16_t count = 0;
    if (port_eeprom_read(BOOT_ADDR, b, 4) == 0) {
        uint16_t v = (uint16_t)(b[0] | (b[1] << 8)), inv = (uint16_t)(b[2] | (b[3] << 8));
        if ((uint16_t)(v + inv) == 0xFFFFu) /* inv holds the complement of v */
            count = v; /* a torn or blank counter starts again from 0 */
    }
    count++;
    b[0] = (uint8_t)count;
    b[1] = (uint8_t)(count >> 8);
    b[2] = (uint8_t)~b[0];
    b[3] = (uint8_t)~b[1];
    port_eeprom_write(BOOT_ADDR, b, 4);
    return count;
}
