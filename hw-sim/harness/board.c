/* Board wiring of docs/hardware.md: SPI -> 64-bit shift-register chain -> latch -> output-enable gate -> lamp
 * triggers -> flashes -> photodiode; camera release lines; interlock switch. Also the safety monitor. */
#include "sim.h"
#include "avr_ioport.h"
#include "avr_spi.h"
#include "sim_time.h"
#include "wiring.h"

#define STR_(x) #x
#define LETTER(id) (STR_(id)[0])

static avr_irq_t *pin_irq(char port, int bit) { return avr_io_getirq(sim.avr, AVR_IOCTL_IOPORT_GETIRQ(port), bit); }

/* Drive an input pin from outside, persistently: simavr re-derives pulled-up inputs on every PORT write of the
 * port unless the level is registered as external (SET_EXTERNAL), which is what a real outside driver is. */
static struct { char port; uint8_t mask, value; } externals[4];

void board_drive(char port, int bit, int level)
{
    int i = 0;
    while (i < 4 && externals[i].port && externals[i].port != port)
        i++;
    if (i == 4)
        return;
    externals[i].port = port;
    externals[i].mask |= (uint8_t)(1 << bit);
    externals[i].value = (uint8_t)((externals[i].value & ~(1 << bit)) | ((level ? 1 : 0) << bit));
    avr_ioport_external_t ext = {.name = port, .mask = externals[i].mask, .value = externals[i].value};
    avr_ioctl(sim.avr, AVR_IOCTL_IOPORT_SET_EXTERNAL(port), &ext);
    avr_raise_irq(pin_irq(port, bit), level ? 1 : 0);
}

static void set_photodiode(void)
{
    board_drive(LETTER(CAPTURE_ID), PHOTODIODE_NUM, sim.emitting > 0);
}

void board_xsync(int closed)
{
    board_drive(LETTER(CAPTURE_ID), XSYNC_NUM, closed ? 0 : 1); /* contact to ground */
    trace_event("\"ev\":\"xsync\",\"closed\":%d", closed);
}

static avr_cycle_count_t flash_on(avr_t *avr, avr_cycle_count_t when, void *param)
{
    (void)avr; (void)when;
    int lamp = (int)(intptr_t)param % LAMPS;
    sim.emitting++;
    trace_event("\"ev\":\"flash_on\",\"lamp\":%d", lamp);
    set_photodiode();
    return 0;
}

static avr_cycle_count_t flash_off(avr_t *avr, avr_cycle_count_t when, void *param)
{
    (void)avr; (void)when;
    int lamp = (int)(intptr_t)param % LAMPS;
    if (sim.emitting > 0)
        sim.emitting--;
    trace_event("\"ev\":\"flash_off\",\"lamp\":%d", lamp);
    set_photodiode();
    return 0;
}

static void trigger_on(int lamp)
{
    avr_cycle_count_t now = sim.avr->cycle;
    uint32_t floor_cycles = avr_usec_to_cycles(sim.avr, sim.min_refire_ms * 1000u);
    if (!sim.interlock_closed)
        violation("lamp %d lit while the interlock is open", lamp);
    monitor_lamp_on(lamp);
    if (sim.ever_fired[lamp] && now - sim.last_fire[lamp] < floor_cycles)
        violation("lamp %d re-fired after %.1f ms (minimum %u ms)", lamp,
                  (double)avr_cycles_to_usec(sim.avr, now - sim.last_fire[lamp]) / 1000.0, sim.min_refire_ms);
    sim.lit_since[lamp] = now;
    sim.last_fire[lamp] = now;
    sim.ever_fired[lamp] = 1;
    trace_event("\"ev\":\"lamp_on\",\"lamp\":%d", lamp);
    /* The light comes from the flash unit wired to this output (another lamp's place under a miswired fault):
       the photodiode sees it all the same, the camera sees that unit's lighting. */
    int unit = sim.wired[lamp];
    if (!sim.dead[unit]) {
        /* A flash tube fires once per trigger edge: light for flash_us after flash_delay_us. */
        avr_cycle_count_t start = now + avr_usec_to_cycles(sim.avr, sim.flash_delay_us);
        avr_cycle_count_t end = start + avr_usec_to_cycles(sim.avr, sim.flash_us);
        avr_cycle_timer_register(sim.avr, start - now, flash_on, (void *)(intptr_t)unit);
        avr_cycle_timer_register(sim.avr, end - now, flash_off, (void *)(intptr_t)(unit + LAMPS));
        camera_on_flash(unit, start, end);
        sim.extra_start[unit] = 0;
        int frame = (int)sim.triggers - 1;
        if (lamp == sim.fault_double_lamp || (sim.fault_double_frame >= 0 && frame == sim.fault_double_frame)) {
            /* Fault double-flash: the unit fires again 3 ms later (a bouncing trigger, a faulty unit). */
            avr_cycle_count_t gap = avr_usec_to_cycles(sim.avr, 3000);
            avr_cycle_timer_register(sim.avr, start - now + gap, flash_on, (void *)(intptr_t)(unit + 2 * LAMPS));
            avr_cycle_timer_register(sim.avr, end - now + gap, flash_off, (void *)(intptr_t)(unit + 3 * LAMPS));
            camera_on_flash_extra(unit, start + gap, end + gap);
            sim.extra_start[unit] = start + gap;
            trace_event("\"ev\":\"fault\",\"what\":\"double-flash\",\"lamp\":%d", lamp);
        }
    }
}

/* An IGBT-controlled flash gives light while its trigger is held: the trigger's end quenches the tube (after the
 * same delay as its start), unless its discharge is over by then. The flash's energy is the part of the decaying
 * discharge it lasted for (camera.c: flash_energy), so a pulse of half the length gives more than half the light. */
static void quench(int unit, avr_cycle_count_t now)
{
    avr_cycle_count_t at = now + avr_usec_to_cycles(sim.avr, sim.flash_delay_us);
    if (at <= sim.flash_start[unit] || at >= sim.flash_end[unit])
        return;
    avr_cycle_count_t lasted = at - sim.flash_start[unit];
    avr_cycle_timer_cancel(sim.avr, flash_off, (void *)(intptr_t)(unit + LAMPS));
    avr_cycle_timer_register(sim.avr, at - now, flash_off, (void *)(intptr_t)(unit + LAMPS));
    camera_on_quench(unit, at);
    if (sim.extra_start[unit]) {   /* a double flash's second one lasts as long as its first */
        avr_cycle_timer_cancel(sim.avr, flash_off, (void *)(intptr_t)(unit + 3 * LAMPS));
        avr_cycle_timer_register(sim.avr, sim.extra_start[unit] + lasted - now, flash_off,
                                 (void *)(intptr_t)(unit + 3 * LAMPS));
        camera_on_quench_extra(unit, sim.extra_start[unit],
                               sim.extra_start[unit] + avr_usec_to_cycles(sim.avr, sim.flash_us),
                               sim.extra_start[unit] + lasted);
        sim.extra_start[unit] = 0;
    }
}

static void trigger_off(int lamp)
{
    double us = (double)avr_cycles_to_usec(sim.avr, sim.avr->cycle - sim.lit_since[lamp]);
    trace_event("\"ev\":\"lamp_off\",\"lamp\":%d,\"on_us\":%.3f", lamp, us);
    if (us > sim.max_pulse_us + 600)
        violation("lamp %d output lasted %.1f us (maximum %u us)", lamp, us, sim.max_pulse_us);
    if (!sim.dead[sim.wired[lamp]])
        quench(sim.wired[lamp], sim.avr->cycle);
}

static void update_outputs(void)
{
    uint64_t lit = sim.oe_low ? sim.latched : 0;
    uint64_t changed = lit ^ sim.lit;
    for (int k = 0; k < LAMPS; k++) {
        if (!(changed & (1ULL << k)))
            continue;
        if (lit & (1ULL << k))
            trigger_on(k);
        else
            trigger_off(k);
    }
    if (__builtin_popcountll(lit) > 1)
        violation("%d lamps lit at once", __builtin_popcountll(lit));
    sim.lit = lit;
    if (lit)
        modlight_sample();
}

static void on_spi_byte(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq; (void)param;
    if (!sim.srclr_low)
        sim.shift = (sim.shift << 8) | (value & 0xFF);
}

static void on_latch(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)param;
    if (!irq->value && value) { /* rising edge: chain -> outputs */
        sim.latched = sim.shift;
        update_outputs();
    }
}

static void on_oe(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq; (void)param;
    sim.oe_low = !value;
    update_outputs();
}

static void on_srclr(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq; (void)param;
    sim.srclr_low = !value;
    if (sim.srclr_low)
        sim.shift = 0;
}

static void on_focus(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)param;
    if (!irq->value != !value)
        trace_event("\"ev\":\"focus\",\"on\":%d", value ? 1 : 0);
}

static void on_led(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)param;
    if (!irq->value != !value)
        trace_event("\"ev\":\"led\",\"on\":%d", value ? 1 : 0);
}

static void on_shutter(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)param;
    if (!irq->value && value) {
        trace_event("\"ev\":\"release\"");
        camera_trigger();
    } else if (irq->value && !value) {
        trace_event("\"ev\":\"release_end\"");
    }
}

void board_set_interlock(int closed)
{
    sim.interlock_closed = closed;
    board_drive(LETTER(INTERLOCK_ID), INTERLOCK_NUM, closed ? 0 : 1);
    trace_event("\"ev\":\"interlock\",\"closed\":%d", closed);
}

/* After a reset of the MCU: every pin is an input again, so the gate's pull-up turns the lamps off. */
void board_reset(void)
{
    sim.oe_low = 0;
    sim.shift = sim.latched = 0;
    update_outputs();
    for (int i = 0; i < 4; i++)
        externals[i].port = 0, externals[i].mask = externals[i].value = 0;
    board_drive(LETTER(CAPTURE_ID), XSYNC_NUM, sim.cam_state == 2 ? 0 : 1);
    board_drive(LETTER(CAPTURE_ID), PHOTODIODE_NUM, sim.emitting > 0);
    board_set_interlock(sim.interlock_closed);
    modlight_reset();
}

void board_init(void)
{
    /* Power-up state of the board: OE pulled up (lamps gated off), X-sync contact open (pulled up). */
    sim.oe_low = 0;
    avr_irq_register_notify(avr_io_getirq(sim.avr, AVR_IOCTL_SPI_GETIRQ(0), SPI_IRQ_OUTPUT), on_spi_byte, NULL);
    avr_irq_register_notify(pin_irq(LETTER(LATCH_ID), LATCH_NUM), on_latch, NULL);
    avr_irq_register_notify(pin_irq(LETTER(OE_ID), OE_NUM), on_oe, NULL);
    avr_irq_register_notify(pin_irq(LETTER(SRCLR_ID), SRCLR_NUM), on_srclr, NULL);
    avr_irq_register_notify(pin_irq(LETTER(RELEASE_ID), SHUTTER_NUM), on_shutter, NULL);
    avr_irq_register_notify(pin_irq(LETTER(RELEASE_ID), FOCUS_NUM), on_focus, NULL);
    avr_irq_register_notify(pin_irq(LETTER(LED_ID), LED_NUM), on_led, NULL);
    board_drive(LETTER(CAPTURE_ID), XSYNC_NUM, 1);
    board_drive(LETTER(CAPTURE_ID), PHOTODIODE_NUM, 0);
    board_set_interlock(sim.interlock_closed);
}
