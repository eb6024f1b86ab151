/* A deliberately unsafe controller program, only for testing the simulator's safety monitor: it lights lamp 5
 * for 20 ms (over the 10 ms maximum), outside any sequence, re-fires it 5 ms later (under the re-fire interval),
 * then lights two lamps at once, releases the camera with the modelling light on and keeps firing with it on, after
 * the interlock opens too. Never flash this to a dome. */
#include <avr/io.h>
#include <util/delay.h>
#include "wiring.h"

static void spi(uint8_t b)
{
    SPDR = b;
    while (!(SPSR & _BV(SPIF)))
        ;
}

static void select(uint8_t reg, uint8_t bits)
{
    for (int8_t r = 7; r >= 0; r--)
        spi(r == reg ? bits : 0);
    PORTB |= _BV(LATCH_NUM);
    PORTB &= (uint8_t)~_BV(LATCH_NUM);
}

int main(void)
{
    DDRB |= _BV(PB0) | _BV(PB1) | _BV(PB2) | _BV(OE_NUM) | _BV(SRCLR_NUM);
    PORTB |= _BV(OE_NUM) | _BV(SRCLR_NUM);
    SPCR = _BV(SPE) | _BV(MSTR);
    select(0, _BV(5));
    PORTB &= (uint8_t)~_BV(OE_NUM); /* on for 20 ms */
    _delay_ms(20);
    PORTB |= _BV(OE_NUM);
    _delay_ms(5);
    PORTB &= (uint8_t)~_BV(OE_NUM); /* again after 5 ms */
    _delay_ms(1);
    PORTB |= _BV(OE_NUM);
    _delay_ms(150);
    select(1, 0x03);                /* lamps 8 and 9 together */
    PORTB &= (uint8_t)~_BV(OE_NUM);
    _delay_ms(1);
    PORTB |= _BV(OE_NUM);
    DDRH |= _BV(MODLIGHT_NUM);      /* the modelling light on for good */
    PORTH |= _BV(MODLIGHT_NUM);
    DDRA |= _BV(SHUTTER_NUM);       /* an exposure with it on */
    PORTA |= _BV(SHUTTER_NUM);
    _delay_ms(50);
    PORTA &= (uint8_t)~_BV(SHUTTER_NUM);
    select(2, _BV(4));              /* then lamp 20 every 200 ms, interlock or not */
    for (;;) {
        _delay_ms(200);
        PORTB &= (uint8_t)~_BV(OE_NUM);
        _delay_ms(1);
        PORTB |= _BV(OE_NUM);
    }
}
