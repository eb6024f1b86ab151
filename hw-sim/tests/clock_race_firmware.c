/* A flash confirmed just before the microsecond clock's timer overflows, for tests/test_clock_race.py: the program
 * fires a lamp so that the photodiode's edge is captured about 60 us before timer 4 overflows, with interrupts
 * off until after the overflow. Both interrupts are then pending, and the overflow's outranks the photodiode's
 * capture. Each round reports the confirmation delay over UART0 as "confirm_us=N" (the flash starts 20 us after
 * the fire in the simulator). Uses the firmware's own clock.c, lamps.c, uart.c and watchdog.c. */
#include <avr/interrupt.h>
#include <avr/io.h>
#include <util/delay.h>
#include "board.h"
#include "pins.h"
#include "port.h"

static void say(const char *s)
{
    while (*s)
        port_serial_write((const uint8_t *)s++, 1);
}

static void say_u32(uint32_t v)
{
    uint8_t b[10];
    uint8_t n = 0;
    do {
        b[sizeof b - 1 - n++] = (uint8_t)('0' + v % 10);
        v /= 10;
    } while (v);
    port_serial_write(b + sizeof b - n, n);
}

int main(void)
{
    lamps_init(); /* (watchdog.c's early_init has gated the lamps off) */
    clock_init();
    uart_init();
    sei();
    for (uint8_t lamp = 0; lamp < 3; lamp++) {
        port_sync_reset();
        port_lamp_select(lamp);
        /* The last round fires mid-period: the plain case, for comparison. */
        uint16_t at = lamp < 2 ? 0xFF00 : 0x4000;
        while (TCNT4 < at || TCNT4 > at + 0x20)
            ;
        port_fire_now(200); /* (leaves interrupts on) */
        cli();
        uint16_t t0 = TCNT4;
        while ((uint16_t)(TCNT4 - t0) < 400) /* 200 us: the flash began at 20 us, the overflow came at ~120 */
            ;
        sei();
        _delay_ms(5);
        struct sync_capture c;
        port_sync_read(&c);
        say("confirm_us=");
        say_u32(c.confirm_count ? c.t_confirm - c.t_fire : 0xFFFFFFFFul);
        say("\n");
        _delay_ms(150); /* over the minimum re-fire interval */
    }
    for (;;)
        ;
}
