/* The simulated dome: shared state of the harness that runs the real firmware .elf in simavr. */
#ifndef SIM_H
#define SIM_H

#include <stdint.h>
#include <stdio.h>
#include "sim_avr.h"

#define LAMPS 64

struct camera_profile {
    const char *name;
    uint32_t shutter_lag_us;  /* release edge -> shutter fully open (X-sync closes) */
    uint32_t exposure_us;     /* shutter fully open for this long (X-sync held closed) */
    uint32_t transfer_us;     /* after closing: image write/transfer; releases are ignored meanwhile */
};

struct sim {
    avr_t *avr;
    double time_scale;        /* simulated seconds per wall second; 0 = as fast as possible */
    FILE *trace;              /* JSON lines, one per line change or exposure */
    /* lamp chain */
    uint64_t shift, latched;
    int oe_low, srclr_low;
    uint64_t lit;             /* trigger outputs currently on */
    avr_cycle_count_t lit_since[LAMPS], last_fire[LAMPS];
    uint8_t ever_fired[LAMPS];
    /* flashes */
    uint32_t flash_delay_us, flash_us; /* trigger to light; the tube's full discharge */
    uint32_t flash_tau_us, flash_ref_us; /* the discharge's time constant; the light time that gives energy 1 */
    uint8_t dead[LAMPS];
    uint8_t wired[LAMPS];     /* the flash unit on each lamp output (the identity unless a miswired fault) */
    avr_cycle_count_t flash_start[LAMPS], flash_end[LAMPS];
    avr_cycle_count_t extra_start[LAMPS];  /* a double-flash fault's second flash (0: none pending) */
    int emitting;             /* flashes giving light now */
    /* camera */
    struct camera_profile cam;
    int cam_enabled, cam_busy_forced, cam_state; /* 0 ready, 1 lag, 2 open, 3 transfer */
    avr_cycle_count_t shutter_open_at;
    uint32_t shot;
    int camera_notify_fd;     /* --camera-notify FIFO: a byte after each exposure and camera_ready trace line */
    double exposure_energy[LAMPS]; /* flash energy inside the current exposure (flash_energy units) */
    /* interlock */
    int interlock_closed;
    /* safety monitor */
    uint32_t max_pulse_us, min_refire_ms;
    uint32_t violations;
    /* host link */
    double noise_rate;
    uint32_t noise_seed;
    uint64_t bytes_in, bytes_out, corrupted, dropped;
    int quit;
    /* faults (see faults.c); frame = index of the camera trigger (release edge or host trigger), from 0 */
    uint32_t triggers;
    int fault_busy_frame, fault_noxsync_frame, fault_brownout_frame, fault_interlock_frame;
    int fault_interlock_close_ms;
    int fault_late_frame;            /* -2: no late X-sync, -1: every frame */
    uint32_t fault_late_us;
    int fault_double_lamp, fault_double_frame; /* -1: none */
    int fault_misfire_frame, fault_misfire_lamp;
    uint32_t resets;
    int reset_pending;
};

extern struct sim sim;

double sim_us(void);                         /* simulated time, microseconds since reset */
void trace_event(const char *fmt, ...) __attribute__((format(printf, 1, 2)));
void violation(const char *fmt, ...) __attribute__((format(printf, 1, 2)));

void board_init(void);
void board_set_interlock(int closed);
void board_drive(char port, int bit, int level);
void board_xsync(int closed);
void camera_init(void);
void camera_trigger(void);                   /* the host fires the camera (as over PTP) */
void camera_on_flash(int lamp, avr_cycle_count_t start, avr_cycle_count_t end);
void camera_on_flash_extra(int lamp, avr_cycle_count_t start, avr_cycle_count_t end);
/* The unit's flash is quenched early (its trigger ended): its light in the exposure is counted again to `end`. */
void camera_on_quench(int lamp, avr_cycle_count_t end);
void camera_on_quench_extra(int lamp, avr_cycle_count_t start, avr_cycle_count_t old_end, avr_cycle_count_t end);
/* The light of a flash from t0 to t1 us after it began, in units of the reference flash (flash_ref_us of light):
 * the tube's output decays as exp(-t/tau), so energy is not proportional to the pulse. */
double flash_energy(double t0_us, double t1_us);
int faults_parse(const char *spec);        /* 0 ok, -1 with a message on stderr */
void faults_init(void);
int faults_on_trigger(void);                /* 1: this trigger is to be ignored (camera busy) */
void faults_brownout(void);
void board_reset(void);
void monitor_from_host(uint8_t b);          /* bytes as the host sent them */
void monitor_to_host(uint8_t b);            /* bytes as the controller sent them */
void monitor_lamp_on(int lamp);
void monitor_reset(void);
void modlight_sample(void);                 /* read the modelling light's output; trace and check it */
void modlight_reset(void);
int hostlink_init(const char *link_path);    /* returns the pty master fd */
void hostlink_poll(void);
int hostlink_idle(void);                     /* every byte read from the pty is delivered */

#endif
