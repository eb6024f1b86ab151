/* Reset cause and watchdog; the earliest code after reset also forces every lamp off. */
#include <avr/io.h>
#include <avr/wdt.h>
#include "board.h"
#include "pins.h"
#include "port.h"
#include "proto_gen.h"

static uint8_t reset_flags __attribute__((section(".noinit")));

/* Runs in .init3, before .data and .bss are set up: gate the lamps off and clear the chain first of all,
 * then take the reset cause and stop a watchdog that may still be running from before the reset. */
void early_init(void) __attribute__((naked, used, section(".init3")));
void early_init(void)
{
    OE_PORT |= _BV(OE_BIT);
    OE_DDR |= _BV(OE_BIT);
    SRCLR_PORT &= (uint8_t)~_BV(SRCLR_BIT);
    SRCLR_DDR |= _BV(SRCLR_BIT);
    reset_flags = MCUSR;
    MCUSR = 0;
    wdt_disable();
}

uint8_t watchdog_reset_cause(void)
{
    uint8_t c = 0;
    if (reset_flags & _BV(PORF)) c |= RESET_CAUSE_POWER_ON;
    if (reset_flags & _BV(EXTRF)) c |= RESET_CAUSE_EXTERNAL;
    if (reset_flags & _BV(BORF)) c |= RESET_CAUSE_BROWN_OUT;
    if (reset_flags & _BV(WDRF)) c |= RESET_CAUSE_WATCHDOG;
    if (reset_flags & _BV(JTRF)) c |= RESET_CAUSE_JTAG;
    return c;
}

/* 250 ms: far above one main-loop pass (tens of microseconds), far below anything a lamp could overheat in. */
void watchdog_start(void) { wdt_enable(WDTO_250MS); }
void port_watchdog_kick(void) { wdt_reset(); }
