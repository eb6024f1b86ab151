/* What the hardware-free core needs from a board port (firmware/avr/ on the controller, a fake in tests). */
#ifndef PORT_H
#define PORT_H

#include <stdint.h>

/* What the X-sync and photodiode interrupts captured since the last port_sync_reset().
 * Times are port_time_us() values taken by hardware input capture, not by software. */
struct sync_capture {
    uint8_t xsync_count;   /* X-sync edges seen */
    uint32_t t_xsync;      /* first X-sync edge */
    uint8_t fired;         /* the armed lamp was enabled (by X-sync or port_fire_now) */
    uint32_t t_fire;       /* outputs enabled */
    uint8_t ended;         /* the pulse has been ended by the timer (or forced off) */
    uint32_t t_end;        /* outputs disabled */
    uint8_t confirm_count; /* photodiode edges seen after the fire */
    uint32_t t_confirm;    /* first photodiode edge after the fire */
};

/* Free-running microsecond clock; wraps every 2^32 us (71.6 minutes). */
uint32_t port_time_us(void);

/* Shift the one-hot pattern for lamp into the register chain and latch it; outputs stay gated off. */
void port_lamp_select(uint8_t lamp);
/* Gate all outputs off at once, disarm, and shift zeros into the chain. */
void port_lamps_off(void);
/* Enable the selected lamp for pulse_us on the next X-sync edge (inside the capture interrupt). */
void port_fire_arm(uint16_t pulse_us);
/* Enable the selected lamp now for pulse_us (test fire). */
void port_fire_now(uint16_t pulse_us);
/* Whether the output-enable gate is open right now. */
uint8_t port_outputs_on(void);

void port_sync_read(struct sync_capture *c);
/* Whether the armed lamp has fired: one byte, read without turning interrupts off (a poll loop of port_sync_read
 * kept them off much of the time, and an X-sync edge then waited for them, delaying its lamp by microseconds). */
uint8_t port_sync_fired(void);
void port_sync_reset(void);

/* Camera remote release lines (through optocouplers): focus/wake and shutter. */
void port_release(uint8_t focus, uint8_t shutter);
/* Dome-closed interlock switch: 1 when closed (safe to fire). */
uint8_t port_interlock_closed(void);
void port_led(uint8_t on);
/* Modelling light brightness, 0-100 % (PWM); 0 is fully off. */
void port_modlight(uint8_t percent);

/* Queue bytes for the host link (blocks while the transmit buffer is full). */
void port_serial_write(const uint8_t *buf, uint8_t len);

/* Persistent storage; both return 0 on success. */
uint8_t port_eeprom_read(uint16_t addr, uint8_t *buf, uint16_t len);
uint8_t port_eeprom_write(uint16_t addr, const uint8_t *buf, uint16_t len);

void port_watchdog_kick(void);

#endif
