/* Fake port: implements port.h over plain variables and a small camera model, for the native unit tests. */
#include <string.h>
#include "fake_port.h"
#include "controller.h"

struct fake fake;

void fake_reset(void)
{
    memset(&fake, 0, sizeof(fake));
    memset(fake.eeprom, 0xFF, sizeof(fake.eeprom));
    fake.now = 1000;
    fake.selected = 255;
    fake.interlock_closed = 1;
    fake.cam.shutter_lag_us = 30000;
    fake.cam.flash_delay_us = 40;
    fake.cam.dead_lamp = 255;
}

static void gate(uint8_t on)
{
    if (on && !fake.gate_on) {
        fake.gate_on = 1;
        if (fake.nfires < FAKE_FIRES_MAX) {
            fake.fires[fake.nfires].lamp = fake.selected;
            fake.fires[fake.nfires].t_on = fake.now;
            fake.fires[fake.nfires].t_off = 0;
        }
    } else if (!on && fake.gate_on) {
        fake.gate_on = 0;
        if (fake.nfires < FAKE_FIRES_MAX)
            fake.fires[fake.nfires++].t_off = fake.now;
    }
}

static void start_pulse(void)
{
    gate(1);
    fake.armed = 0;
    fake.cap.fired = 1;
    fake.cap.t_fire = fake.now;
    fake.pulse_end = fake.now + fake.pulse_us;
    if (fake.cam.enabled && fake.selected != 255 && fake.selected != fake.cam.dead_lamp) {
        fake.pd_pending = 1;
        fake.t_pd_due = fake.now + fake.cam.flash_delay_us;
    }
}

void fake_xsync(void)
{
    if (fake.cap.xsync_count++ == 0)
        fake.cap.t_xsync = fake.now;
    if (fake.armed)
        start_pulse();
}

void fake_photodiode(void)
{
    if (!fake.cap.fired)
        return;
    if (fake.cap.confirm_count++ == 0)
        fake.cap.t_confirm = fake.now;
}

static void tick_hardware(void)
{
    if (fake.gate_on && !fake.stuck_gate && (int32_t)(fake.now - fake.pulse_end) >= 0) {
        gate(0);
        fake.cap.ended = 1;
        fake.cap.t_end = fake.now;
    }
    if (fake.xsync_pending && (int32_t)(fake.now - fake.t_xsync_due) >= 0) {
        fake.xsync_pending = 0;
        fake_xsync();
        if (fake.cam.double_xsync) {
            fake.second_pending = 1;
            fake.t_second_due = fake.now + 2000;
        }
    }
    if (fake.second_pending && (int32_t)(fake.now - fake.t_second_due) >= 0) {
        fake.second_pending = 0;
        fake_xsync();
    }
    if (fake.pd_pending && (int32_t)(fake.now - fake.t_pd_due) >= 0) {
        fake.pd_pending = 0;
        fake_photodiode();
    }
}

void fake_run(uint32_t us, uint32_t step_us)
{
    uint32_t end = fake.now + us;
    while ((int32_t)(end - fake.now) > 0) {
        fake.now += step_us;
        tick_hardware();
        if (fake.modlight && (fake.shutter || fake.gate_on))
            fake.modlight_exposed++;
        controller_poll();
    }
}

void fake_rx(const uint8_t *buf, uint32_t len)
{
    for (uint32_t i = 0; i < len; i++)
        controller_rx(buf[i]);
}

/* ---- port.h ---- */
uint32_t port_time_us(void) { return fake.now; }
void port_lamp_select(uint8_t lamp) { fake.selected = lamp; }

void port_lamps_off(void)
{
    if (fake.gate_on) {
        gate(0);
        fake.cap.ended = 1;
        fake.cap.t_end = fake.now;
    }
    fake.armed = 0;
    fake.selected = 255;
}

void port_fire_arm(uint16_t pulse_us) { fake.armed = 1; fake.pulse_us = pulse_us; }
void port_fire_now(uint16_t pulse_us) { fake.pulse_us = pulse_us; start_pulse(); }
uint8_t port_outputs_on(void) { return fake.gate_on; }
uint8_t port_sync_fired(void)
{
    if (fake.xsync_in_read) {
        /* The main loop read `now` a moment ago; the capture that happens now is later than that. */
        fake.xsync_in_read = 0;
        fake.now += 3;
        fake_xsync();
    }
    return fake.cap.fired;
}
void port_sync_read(struct sync_capture *c) { *c = fake.cap; }
void port_sync_reset(void) { memset(&fake.cap, 0, sizeof(fake.cap)); }

void port_release(uint8_t focus, uint8_t shutter)
{
    if (shutter && !fake.shutter && fake.cam.enabled && !fake.cam.busy) {
        fake.xsync_pending = 1;
        fake.t_xsync_due = fake.now + fake.cam.shutter_lag_us;
    }
    fake.focus = focus;
    fake.shutter = shutter;
}

uint8_t port_interlock_closed(void) { return fake.interlock_closed; }
void port_led(uint8_t on) { (void)on; }
void port_modlight(uint8_t percent) { fake.modlight = percent; }

void port_serial_write(const uint8_t *buf, uint8_t len)
{
    for (uint8_t i = 0; i < len && fake.out_len < FAKE_OUT_MAX; i++)
        fake.out[fake.out_len++] = buf[i];
}

uint8_t port_eeprom_read(uint16_t addr, uint8_t *buf, uint16_t len)
{
    if (addr + len > FAKE_EEPROM)
        return 1;
    memcpy(buf, &fake.eeprom[addr], len);
    return 0;
}

uint8_t port_eeprom_write(uint16_t addr, const uint8_t *buf, uint16_t len)
{
    if (addr + len > FAKE_EEPROM)
        return 1;
    memcpy(&fake.eeprom[addr], buf, len);
    if (fake.eeprom_fail)
        fake.eeprom[addr] ^= 0x01; /* a cell that does not hold what was written */
    return 0;
}

void port_watchdog_kick(void) {}
