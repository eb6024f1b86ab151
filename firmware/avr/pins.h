/* Register names for the pins of wiring.h (ATmega2560 / Arduino Mega 2560). */
#ifndef PINS_H
#define PINS_H

#include <avr/io.h>
#include "wiring.h"

#define PINS_CAT(a, b) a##b
#define PORT_OF(id) PINS_CAT(PORT, id)
#define DDR_OF(id) PINS_CAT(DDR, id)
#define PIN_OF(id) PINS_CAT(PIN, id)

#define SPI_DDR DDRB
#define SPI_SS_BIT PB0
#define SPI_SCK_BIT PB1
#define SPI_MOSI_BIT PB2

#define LATCH_PORT PORT_OF(LATCH_ID)
#define LATCH_BIT LATCH_NUM
#define OE_PORT PORT_OF(OE_ID)
#define OE_DDR DDR_OF(OE_ID)
#define OE_BIT OE_NUM
#define SRCLR_PORT PORT_OF(SRCLR_ID)
#define SRCLR_DDR DDR_OF(SRCLR_ID)
#define SRCLR_BIT SRCLR_NUM

#define RELEASE_PORT PORT_OF(RELEASE_ID)
#define RELEASE_DDR DDR_OF(RELEASE_ID)
#define FOCUS_BIT FOCUS_NUM
#define SHUTTER_BIT SHUTTER_NUM

#define XSYNC_PORT PORT_OF(CAPTURE_ID)
#define XSYNC_BIT XSYNC_NUM
#define PHOTODIODE_BIT PHOTODIODE_NUM

#define INTERLOCK_PIN PIN_OF(INTERLOCK_ID)
#define INTERLOCK_PORT PORT_OF(INTERLOCK_ID)
#define INTERLOCK_BIT INTERLOCK_NUM

#define MODLIGHT_PORT PORT_OF(MODLIGHT_ID)
#define MODLIGHT_DDR DDR_OF(MODLIGHT_ID)
#define MODLIGHT_BIT MODLIGHT_NUM

#define LED_PORT PORT_OF(LED_ID)
#define LED_DDR DDR_OF(LED_ID)
#define LED_BIT LED_NUM

/* GPIOR0 bit 0 = "armed": tested by the X-sync interrupt without touching SREG. Bit 1 = a Timer 4 overflow taken
 * but not yet counted: set by its interrupt's first instruction, before it lets the X-sync interrupt in (clock.c). */
#define FLAGS_GPIOR GPIOR0
#define ARMED_BIT 0
#define OVF_PENDING_BIT 1
/* GPIOR1: the byte the UART receive interrupt has just taken from UDR0 (uart.c). */
#define RX_BYTE_GPIOR GPIOR1

#if BOARD_F_CPU != F_CPU
#error "F_CPU must match the board clock in wiring.h"
#endif

#endif
