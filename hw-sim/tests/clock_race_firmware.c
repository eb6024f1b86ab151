/* A flash confirmed just before the microsecond clock's timer overflows, for tests/test_clock_race.py: the program
 * fires a lamp so that the photodiode's edge is captured about 60 us before timer 4 overflows, with interrupts
 * off until after the overflow. Both interrupts are then pending, and the overflow's outranks the photodiode's
 * capture. Each round reports the confirmation delay over UART0 as "confirm_us=N" (the flash starts 20 us after
 * the fire in the simulator). Then it reads the clock back to back with interrupts on and reports whether any
 * reading went backwards or jumped ("clock_reads=N backwards=B jumps=J"). Uses the firmware's own clock.c, lamps.c,
 * uart.c and watchdog.c. */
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
    /* Then the clock read with interrupts on: 0.2 s of port_time_us back to back, across six overflows of timer 4,
     * with a 10 us pulse every millisecond (its end's compare interrupt reads TCNT4 through the high-byte latch
     * the main code reads it through too). Each reading must be within 100 us after the one before, or at most a
     * microsecond before it: simavr re-bases timer 4 when OCR4A is written (every fire) and drops the part of a
     * tick gone by, so TCNT4 can read a tick (0.5 us) less than just before. A race would show as 32768 us (an
     * overflow missed or counted twice) or 128 us (a torn high byte). */
    uint32_t reads = 0, backwards = 0, jumps = 0, prev = port_time_us(), start = prev, next_pulse = prev + 1000;
    while (prev - start < 200000UL) {
        uint32_t now = port_time_us();
        if ((int32_t)(now - prev) < -1)
            backwards++;
        else if (now - prev > 100)
            jumps++;
        if ((int32_t)(now - next_pulse) >= 0) {
            port_fire_now(10);
            next_pulse = now + 1000;
        }
        prev = now;
        reads++;
    }
    /* And on purpose across the overflow: three reads in a row, started one step (about a tick) later at each of
     * 64 overflows, so that the wrap falls into every part of a read. */
    for (uint8_t k = 0; k < 64; k++) {
        while (TCNT4 < 0xFFD0 || TCNT4 > 0xFFE0)
            ;
        for (volatile uint8_t d = 0; d < k; d++)
            ;
        uint32_t a = port_time_us(), b = port_time_us(), c = port_time_us();
        if ((int32_t)(b - a) < -1 || (int32_t)(c - b) < -1)
            backwards++;
        if (c - a > 100 && (int32_t)(c - a) > 0)
            jumps++;
        reads += 3;
    }
    say("clock_reads=");
    say_u32(reads);
    say(" backwards=");
    say_u32(backwards);
    say(" jumps=");
    say_u32(jumps);
    say("\n");
    for (;;)
        ;
}
