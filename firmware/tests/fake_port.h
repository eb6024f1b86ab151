/* A port for native tests: time is a variable, the camera and photodiode are driven by the test. */
#ifndef FAKE_PORT_H
#define FAKE_PORT_H

#include <stdint.h>
#include "port.h"

#define FAKE_OUT_MAX 65536
#define FAKE_FIRES_MAX 1024
#define FAKE_EEPROM 4096

struct fake_fire { uint8_t lamp; uint32_t t_on, t_off; };

struct fake_camera {
    uint8_t enabled;            /* release line -> X-sync after shutter_lag_us */
    uint32_t shutter_lag_us;
    uint32_t flash_delay_us;    /* lamp on -> photodiode edge */
    uint8_t dead_lamp;          /* this lamp gives no light (255: none) */
    uint8_t double_xsync;       /* send a second X-sync edge 2 ms after the first */
    uint8_t busy;               /* ignore releases */
};

struct fake {
    uint32_t now;
    uint8_t out[FAKE_OUT_MAX];
    uint32_t out_len;
    struct fake_fire fires[FAKE_FIRES_MAX];
    uint32_t nfires;
    uint8_t selected;           /* lamp in the chain, 255 when cleared */
    uint8_t gate_on;
    uint8_t armed;
    uint16_t pulse_us;
    uint32_t pulse_end;
    struct sync_capture cap;
    uint8_t focus, shutter;
    uint8_t interlock_closed;
    uint8_t eeprom[FAKE_EEPROM];
    uint8_t eeprom_fail;
    struct fake_camera cam;
    uint32_t t_shutter;         /* when the shutter line went high */
    uint8_t xsync_pending, pd_pending, second_pending;
    uint32_t t_xsync_due, t_pd_due, t_second_due;
    uint8_t stuck_gate;         /* fault: the pulse timer never ends the pulse */
    uint8_t xsync_in_read;
    uint8_t modlight;           /* the modelling light's level, % */
    uint32_t modlight_exposed;  /* times it was on while the shutter was open or a lamp was lit */      /* race: an X-sync interrupt lands 3 us into the next port_sync_fired() */
};

extern struct fake fake;

void fake_reset(void);
/* Advance time in steps of step_us, calling controller_poll() after each, with the camera model running. */
void fake_run(uint32_t us, uint32_t step_us);
void fake_xsync(void);
void fake_photodiode(void);
/* Feed bytes to the controller as if received on the UART. */
void fake_rx(const uint8_t *buf, uint32_t len);

#endif
