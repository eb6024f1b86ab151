/* Fault injection: --fault NAME[:key=value,...]. Frame-indexed faults count camera triggers from 0. */
#include <stdlib.h>
#include <string.h>
#include "sim.h"
#include "sim_time.h"

static int get(const char *args, const char *key, double *out)
{
    size_t n = strlen(key);
    for (const char *p = args; p && *p; p = strchr(p, ',') ? strchr(p, ',') + 1 : NULL)
        if (!strncmp(p, key, n) && p[n] == '=') {
            *out = atof(p + n + 1);
            return 1;
        }
    return 0;
}

void faults_init(void)
{
    sim.fault_busy_frame = sim.fault_noxsync_frame = sim.fault_brownout_frame = sim.fault_interlock_frame = -1;
    sim.fault_late_frame = -2;
    sim.fault_double_lamp = sim.fault_double_frame = -1;
    sim.fault_misfire_frame = sim.fault_misfire_lamp = -1;
    sim.fault_interlock_close_ms = -1;
    for (int k = 0; k < LAMPS; k++)
        sim.wired[k] = (uint8_t)k;
}

int faults_parse(const char *spec)
{
    char name[32];
    const char *colon = strchr(spec, ':');
    size_t n = colon ? (size_t)(colon - spec) : strlen(spec);
    const char *args = colon ? colon + 1 : "";
    double v, frame = -1;
    if (n >= sizeof(name))
        n = sizeof(name) - 1;
    memcpy(name, spec, n);
    name[n] = 0;
    int has_frame = get(args, "frame", &frame);
    if (!strcmp(name, "misfire")) {
        if (!get(args, "lamp", &v) || v < 0 || v >= LAMPS)
            goto need;
        if (has_frame) {
            sim.fault_misfire_lamp = (int)v;
            sim.fault_misfire_frame = (int)frame;
        } else {
            sim.dead[(int)v] = 1;
        }
    } else if (!strcmp(name, "miswired")) {
        double to;
        if (!get(args, "lamp", &v) || v < 0 || v >= LAMPS || !get(args, "to", &to) || to < 0 || to >= LAMPS)
            goto need;
        sim.wired[(int)v] = (uint8_t)to;     /* lamp v's output cable goes to the flash unit at lamp to's place */
    } else if (!strcmp(name, "double-flash")) {
        if (get(args, "lamp", &v))
            sim.fault_double_lamp = (int)v;
        else if (has_frame)
            sim.fault_double_frame = (int)frame;
        else
            goto need;
    } else if (!strcmp(name, "late-xsync")) {
        sim.fault_late_frame = has_frame ? (int)frame : -1;
        sim.fault_late_us = get(args, "us", &v) ? (uint32_t)v : 30000;
    } else if (!strcmp(name, "no-xsync")) {
        if (!has_frame) goto need;
        sim.fault_noxsync_frame = (int)frame;
    } else if (!strcmp(name, "camera-busy")) {
        if (!has_frame) goto need;
        sim.fault_busy_frame = (int)frame;
    } else if (!strcmp(name, "brownout")) {
        if (!has_frame) goto need;
        sim.fault_brownout_frame = (int)frame;
    } else if (!strcmp(name, "interlock")) {
        if (!has_frame) goto need;
        sim.fault_interlock_frame = (int)frame;
        sim.fault_interlock_close_ms = get(args, "close_ms", &v) ? (int)v : -1;
    } else if (!strcmp(name, "serial-noise")) {
        if (!get(args, "rate", &v)) goto need;
        sim.noise_rate = v;
        if (get(args, "seed", &v))
            sim.noise_seed = (uint32_t)v;
    } else {
        fprintf(stderr, "domesim: unknown fault %s (misfire, miswired, double-flash, late-xsync, no-xsync, camera-busy, "
                        "brownout, interlock, serial-noise; drift and unplug are the Python camera's)\n", name);
        return -1;
    }
    return 0;
need:
    fprintf(stderr, "domesim: fault %s is missing a parameter (see hw-sim/README.md)\n", spec);
    return -1;
}

static avr_cycle_count_t close_interlock(avr_t *avr, avr_cycle_count_t when, void *param)
{
    (void)avr; (void)when; (void)param;
    board_set_interlock(1);
    return 0;
}

/* Called at every camera trigger, before the camera reacts. */
int faults_on_trigger(void)
{
    int frame = (int)sim.triggers++;
    if (frame == sim.fault_interlock_frame) {
        board_set_interlock(0);
        if (sim.fault_interlock_close_ms >= 0)
            avr_cycle_timer_register_usec(sim.avr, (uint32_t)sim.fault_interlock_close_ms * 1000u, close_interlock,
                                          NULL);
    }
    if (frame == sim.fault_brownout_frame) {
        /* Not from inside a pin callback or a cycle timer: the main loop resets the MCU between instructions. */
        sim.reset_pending = 1;
        return 1;
    }
    if (sim.fault_misfire_frame >= 0)
        sim.dead[sim.fault_misfire_lamp] = frame == sim.fault_misfire_frame;
    trace_event("\"ev\":\"trigger\",\"frame\":%d", frame);
    return frame == sim.fault_busy_frame;
}

void faults_brownout(void)
{
    trace_event("\"ev\":\"brownout\"");
    avr_reset(sim.avr);
    sim.avr->data[0x54] = 0x04; /* MCUSR = BORF: what the reset-cause logic will read */
    sim.avr->state = cpu_Running;
    board_reset();
    monitor_reset();
    sim.resets++;
}
