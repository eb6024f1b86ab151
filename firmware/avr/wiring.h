/* The controller's wiring as plain port letters and bit numbers: one source for the firmware (pins.h) and for
 * the simulator harness (hw-sim/), which wires its models to the same pins. See docs/hardware.md. */
#ifndef WIRING_H
#define WIRING_H

#define HOST_BAUD 500000UL       /* UART0, PE0/PE1 (D0/D1); exact at 16 MHz with U2X (UBRR = 3) */
#define BOARD_F_CPU 16000000UL

/* Lamp chain: 8 x TPIC6B595 on SPI (SCK PB1/D52, MOSI PB2/D51). Register 0 (nearest the MCU) = lamps 0-7. */
#define LATCH_ID B               /* RCK, on the SPI SS pin (it must be an output in master mode anyway) */
#define LATCH_NUM 0              /* D53 */
#define OE_ID B                  /* /G, active low, 10k pull-up on the board: lamps off through reset */
#define OE_NUM 4                 /* D10 (PORTB is in sbi/cbi range, which the X-sync interrupt relies on) */
#define SRCLR_ID B               /* /SRCLR, active low */
#define SRCLR_NUM 5              /* D11 */

/* Camera remote release through optocouplers (high = contact closed). */
#define RELEASE_ID A
#define FOCUS_NUM 0              /* D22 */
#define SHUTTER_NUM 1            /* D23 */

/* Camera X-sync contact to ground: ICP4, falling edge, pull-up. Photodiode comparator: ICP5, rising edge. */
#define CAPTURE_ID L
#define XSYNC_NUM 0              /* PL0, D49 */
#define PHOTODIODE_NUM 1         /* PL1, D48 */

/* Dome-closed interlock: switch to ground when closed, pull-up; open or broken wire reads "open". */
#define INTERLOCK_ID A
#define INTERLOCK_NUM 2          /* D24 */

/* Modelling light: the LED driver's PWM input (a MOSFET gate with a 10k pull-down on the board: off through reset).
 * OC2B, Timer 2 fast PWM. */
#define MODLIGHT_ID H
#define MODLIGHT_NUM 6           /* PH6, D9 */

/* Status LED (the board's L LED). */
#define LED_ID B
#define LED_NUM 7                /* D13 */

#endif
