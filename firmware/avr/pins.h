/* Every pin the controller uses, in one place (ATmega2560 / Arduino Mega 2560); see docs/hardware.md. */
#ifndef PINS_H
#define PINS_H

#include <avr/io.h>

/* Host link: UART0 on PE0 (RXD0, D0) / PE1 (TXD0, D1), through the board's USB-serial bridge. */
#define HOST_BAUD 250000UL          /* exact at 16 MHz with U2X (UBRR = 7) */

/* Lamp chain: 8 x TPIC6B595 on SPI. Register 0 (nearest the MCU) drives lamps 0-7. */
#define SPI_DDR DDRB
#define SPI_SS_BIT PB0              /* D53: master-mode SS, used as the chain's RCK (latch) */
#define SPI_SCK_BIT PB1             /* D52 */
#define SPI_MOSI_BIT PB2            /* D51 */
#define LATCH_PORT PORTB
#define LATCH_BIT PB0
/* Output enable (/G, active low), with a 10k pull-up on the board so lamps stay off through reset. */
#define OE_PORT PORTB
#define OE_DDR DDRB
#define OE_BIT PB4                  /* D10; PORTB is in sbi/cbi range, which the X-sync interrupt relies on */
/* Shift-register clear (/SRCLR, active low): clears the chain before SPI is even set up. */
#define SRCLR_PORT PORTB
#define SRCLR_DDR DDRB
#define SRCLR_BIT PB5               /* D11 */

/* Camera remote release, through optocouplers (high = LED on = contact closed). */
#define RELEASE_PORT PORTA
#define RELEASE_DDR DDRA
#define FOCUS_BIT PA0               /* D22 */
#define SHUTTER_BIT PA1             /* D23 */

/* Camera X-sync (hot shoe / PC-sync, contact to ground): ICP4 on PL0 (D49), falling edge, pull-up. */
#define XSYNC_PORT PORTL
#define XSYNC_BIT PL0
/* Flash-confirm photodiode comparator (high on light): ICP5 on PL1 (D48), rising edge. */
#define PHOTODIODE_BIT PL1

/* Dome-closed interlock: switch to ground when closed, pull-up; an open or broken wire reads "open". */
#define INTERLOCK_PIN PINA
#define INTERLOCK_PORT PORTA
#define INTERLOCK_BIT PA2           /* D24 */

/* Status LED: the board's L LED. */
#define LED_PORT PORTB
#define LED_DDR DDRB
#define LED_BIT PB7                 /* D13 */

/* GPIOR0 bit 0 = "armed": tested by the X-sync interrupt without touching SREG. */
#define ARMED_GPIOR GPIOR0
#define ARMED_BIT 0

#endif
