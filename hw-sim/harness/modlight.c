/* The modelling light as the board sees it: the PWM duty on its pin, read from the timer and port registers,
 * traced when it changes (the simulated camera's live view is lit by it), and a safety violation whenever it is
 * on during an exposure or while a lamp is lit. */
#include "sim.h"
#include "wiring.h"

/* ATmega2560 data-space addresses and bits (datasheet register summary), for the pin and timer of wiring.h:
 * OC2B is PH6. */
#define TCCR2A_ADDR 0xB0
#define OCR2B_ADDR 0xB4
#define DDRH_ADDR 0x101
#define PORTH_ADDR 0x102
#define COM2B1_BIT 5

static int level = -1;      /* % last traced, -1: none yet */
static uint32_t warned_shot = UINT32_MAX;
static uint64_t warned_lit;

/* The output's duty now, %: PWM when OC2B drives the pin, else the pin's plain level. */
static int duty_percent(void)
{
    const uint8_t *d = sim.avr->data;
    if (!(d[DDRH_ADDR] & (1 << MODLIGHT_NUM)))
        return 0; /* an input: the board's pull-down holds the driver off */
    if (d[TCCR2A_ADDR] & (1 << COM2B1_BIT))
        return (d[OCR2B_ADDR] * 100 + 127) / 255;
    return d[PORTH_ADDR] & (1 << MODLIGHT_NUM) ? 100 : 0;
}

void modlight_sample(void)
{
    int now = duty_percent();
    if (now != level) {
        level = now;
        trace_event("\"ev\":\"modlight\",\"level\":%d", now);
    }
    if (!now) {
        warned_lit = 0;
        return;
    }
    if (sim.cam_state == 2 && warned_shot != sim.shot) { /* shutter open */
        warned_shot = sim.shot;
        violation("modelling light on (%d %%) during exposure %u", now, sim.shot);
    }
    if (sim.lit && sim.lit != warned_lit) {
        warned_lit = sim.lit;
        violation("modelling light on (%d %%) while a lamp is lit", now);
    }
}

/* After an MCU reset every pin is an input: the light is off, and is traced so. */
void modlight_reset(void)
{
    level = -1;
    modlight_sample();
}
