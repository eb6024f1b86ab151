/* Controller entry point: bring the board up (lamps already off), then run the core forever. */
#include <avr/interrupt.h>
#include "board.h"
#include "controller.h"

int main(void)
{
    uint8_t cause = watchdog_reset_cause();
    lamps_init();
    lines_init();
    modlight_pwm_init();
    clock_init();
    uart_init();
    watchdog_start();
    sei();
    controller_init(cause);
    for (;;) {
        int16_t b;
        while ((b = uart_getc()) >= 0)
            controller_rx((uint8_t)b);
        controller_poll();
    }
}
