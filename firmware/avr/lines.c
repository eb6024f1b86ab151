/* Plain digital lines: camera release, dome interlock, status LED. */
#include <avr/io.h>
#include "board.h"
#include "pins.h"
#include "port.h"

void lines_init(void)
{
    RELEASE_PORT &= (uint8_t)~(_BV(FOCUS_BIT) | _BV(SHUTTER_BIT));
    RELEASE_DDR |= _BV(FOCUS_BIT) | _BV(SHUTTER_BIT);
    INTERLOCK_PORT |= _BV(INTERLOCK_BIT); /* pull-up */
    LED_DDR |= _BV(LED_BIT);
}

void port_release(uint8_t focus, uint8_t shutter)
{
    uint8_t v = RELEASE_PORT & (uint8_t)~(_BV(FOCUS_BIT) | _BV(SHUTTER_BIT));
    if (focus)
        v |= _BV(FOCUS_BIT);
    if (shutter)
        v |= _BV(SHUTTER_BIT);
    RELEASE_PORT = v;
}

uint8_t port_interlock_closed(void) { return !(INTERLOCK_PIN & _BV(INTERLOCK_BIT)); }

void port_led(uint8_t on)
{
    if (on)
        LED_PORT |= _BV(LED_BIT);
    else
        LED_PORT &= (uint8_t)~_BV(LED_BIT);
}
