/* Internal interfaces between the files of the AVR port (the core only sees port.h). */
#ifndef BOARD_H
#define BOARD_H

#include <stdint.h>

void clock_init(void);           /* timers 4 and 5: the microsecond clock and both input captures */
void lamps_init(void);
void uart_init(void);
int16_t uart_getc(void);         /* -1 when nothing was received */
void lines_init(void);           /* release, interlock, LED */
void modlight_pwm_init(void);    /* timer 2: the modelling light's PWM, output low */
uint8_t watchdog_reset_cause(void);
void watchdog_start(void);

#endif
