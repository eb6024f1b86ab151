/* Modelling light output: Timer 2 fast PWM on OC2B, or the pin held plainly low (0 %) or high (100 %). */
#include <avr/io.h>
#include "board.h"
#include "pins.h"
#include "port.h"

void modlight_pwm_init(void)
{
    MODLIGHT_PORT &= (uint8_t)~_BV(MODLIGHT_BIT);
    MODLIGHT_DDR |= _BV(MODLIGHT_BIT);
    TCCR2A = _BV(WGM21) | _BV(WGM20); /* fast PWM, OC2B disconnected until a level between 1 and 99 % */
    TCCR2B = _BV(CS21);               /* /8: 7.8 kHz, above what a camera's live view or an eye sees */
    OCR2B = 0;
}

void port_modlight(uint8_t percent)
{
    if (percent == 0 || percent >= 100) {
        /* Fast PWM with OCR2B = 0 still gives one clock of high per cycle: the ends are plain pin levels. */
        TCCR2A &= (uint8_t)~(_BV(COM2B1) | _BV(COM2B0));
        if (percent)
            MODLIGHT_PORT |= _BV(MODLIGHT_BIT);
        else
            MODLIGHT_PORT &= (uint8_t)~_BV(MODLIGHT_BIT);
        return;
    }
    OCR2B = (uint8_t)(((uint16_t)percent * 255u + 50u) / 100u);
    TCCR2A |= _BV(COM2B1);
}
