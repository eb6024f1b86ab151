/* Lamp chain over SPI: select one lamp (latched, gated off), or clear all. */
#include <avr/io.h>
#include <util/atomic.h>
#include "board.h"
#include "pins.h"
#include "port.h"
#include "proto_gen.h"

static void spi_byte(uint8_t b)
{
    SPDR = b;
    while (!(SPSR & _BV(SPIF)))
        ;
}

static void chain_write(uint8_t lamp)
{
    /* The first byte shifted travels furthest: send register 7 (lamps 56-63) first. */
    for (int8_t reg = PROTO_LAMP_COUNT / 8 - 1; reg >= 0; reg--)
        spi_byte(lamp / 8 == (uint8_t)reg ? (uint8_t)_BV(lamp & 7) : 0);
    LATCH_PORT |= _BV(LATCH_BIT);
    LATCH_PORT &= (uint8_t)~_BV(LATCH_BIT);
}

void lamps_init(void)
{
    SPI_DDR |= _BV(SPI_SS_BIT) | _BV(SPI_SCK_BIT) | _BV(SPI_MOSI_BIT);
    LATCH_PORT &= (uint8_t)~_BV(LATCH_BIT);
    SPCR = _BV(SPE) | _BV(MSTR);  /* mode 0, MSB first */
    SPSR = _BV(SPI2X);            /* 8 MHz */
    SRCLR_PORT |= _BV(SRCLR_BIT); /* release the clear that early_init() held */
    chain_write(0xFF);            /* lamp 255: no register matches, all zeros */
}

void port_lamp_select(uint8_t lamp)
{
    chain_write(lamp < PROTO_LAMP_COUNT ? lamp : 0xFF); /* no such lamp: zeros (port_lamps_off, ambient frames) */
}
