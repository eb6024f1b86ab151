/* Camera model: release -> shutter lag -> shutter open (X-sync contact closed) -> exposure -> closed ->
 * transfer (busy, releases ignored) -> ready. Records, for every exposure, the flash energy of each lamp that
 * fell inside the shutter-open window. */
#include <math.h>
#include <string.h>
#include <unistd.h>
#include "sim.h"
#include "sim_time.h"

enum { CAM_READY, CAM_LAG, CAM_OPEN, CAM_TRANSFER };

static avr_cycle_count_t xsync_late(avr_t *avr, avr_cycle_count_t when, void *param);

/* The simulated camera (host/dome/camera/simulated.py) reads the trace when woken by this, rather than polling
 * it: polled every 0.1 ms, it saw a camera_ready 0.24 ms after it was written, on every frame. (A full FIFO
 * means a wake-up is already waiting: the byte is not needed.) */
static void notify_camera(void)
{
    if (sim.camera_notify_fd >= 0 && write(sim.camera_notify_fd, "\n", 1) < 0) {
        /* EAGAIN: full */
    }
}

static avr_cycle_count_t ready_again(avr_t *avr, avr_cycle_count_t when, void *param)
{
    (void)avr; (void)when; (void)param;
    sim.cam_state = CAM_READY;
    trace_event("\"ev\":\"camera_ready\"");
    notify_camera();
    return 0;
}

static avr_cycle_count_t shutter_close(avr_t *avr, avr_cycle_count_t when, void *param)
{
    (void)when; (void)param;
    avr_cycle_timer_cancel(avr, xsync_late, NULL); /* an X-sync later than the exposure never comes */
    board_xsync(0);
    double open_us = (double)avr_cycles_to_usec(avr, avr->cycle - sim.shutter_open_at);
    char lamps[LAMPS * 24] = "";
    size_t n = 0;
    for (int k = 0; k < LAMPS; k++)
        if (sim.exposure_energy[k] > 0)
            n += (size_t)snprintf(lamps + n, sizeof(lamps) - n, "%s\"%d\":%.4f", n ? "," : "", k,
                                  sim.exposure_energy[k]);
    trace_event("\"ev\":\"exposure\",\"shot\":%u,\"t_open_us\":%.3f,\"open_us\":%.3f,\"lamps\":{%s}", sim.shot,
                (double)avr_cycles_to_usec(avr, sim.shutter_open_at), open_us, lamps);
    notify_camera();
    sim.shot++;
    sim.cam_state = CAM_TRANSFER;
    avr_cycle_timer_register_usec(avr, sim.cam.transfer_us, ready_again, NULL);
    return 0;
}

static avr_cycle_count_t xsync_late(avr_t *avr, avr_cycle_count_t when, void *param)
{
    (void)avr; (void)when; (void)param;
    board_xsync(1);
    return 0;
}

static avr_cycle_count_t shutter_open(avr_t *avr, avr_cycle_count_t when, void *param)
{
    (void)when;
    int frame = (int)(intptr_t)param;
    memset(sim.exposure_energy, 0, sizeof(sim.exposure_energy));
    sim.shutter_open_at = avr->cycle;
    sim.cam_state = CAM_OPEN;
    modlight_sample();
    /* Flashes already burning when the shutter opens count for the part inside the window. */
    for (int k = 0; k < LAMPS; k++)
        if (sim.flash_end[k] > avr->cycle && sim.flash_start[k] < avr->cycle)
            camera_on_flash(k, sim.flash_start[k], sim.flash_end[k]);
    if (frame == sim.fault_noxsync_frame) {
        trace_event("\"ev\":\"fault\",\"what\":\"no-xsync\",\"frame\":%d", frame);
    } else if (sim.fault_late_frame == -1 || frame == sim.fault_late_frame) {
        trace_event("\"ev\":\"fault\",\"what\":\"late-xsync\",\"frame\":%d,\"us\":%u", frame, sim.fault_late_us);
        avr_cycle_timer_register_usec(avr, sim.fault_late_us, xsync_late, NULL);
    } else {
        board_xsync(1);
    }
    avr_cycle_timer_register_usec(avr, sim.cam.exposure_us, shutter_close, NULL);
    return 0;
}

void camera_trigger(void)
{
    int frame = (int)sim.triggers;
    int busy = faults_on_trigger();
    if (busy || !sim.cam_enabled || sim.cam_busy_forced || sim.cam_state != CAM_READY) {
        trace_event("\"ev\":\"release_ignored\",\"camera_state\":%d", sim.cam_state);
        return;
    }
    sim.cam_state = CAM_LAG;
    avr_cycle_timer_register_usec(sim.avr, sim.cam.shutter_lag_us, shutter_open, (void *)(intptr_t)frame);
}

double flash_energy(double t0_us, double t1_us)
{
    double tau = sim.flash_tau_us, ref = sim.flash_ref_us < sim.flash_us ? sim.flash_ref_us : sim.flash_us;
    if (t1_us <= t0_us)
        return 0;
    if (tau <= 0)
        return (t1_us - t0_us) / ref;     /* a lamp of constant output */
    return (exp(-t0_us / tau) - exp(-t1_us / tau)) / (1 - exp(-ref / tau));
}

/* The energy of a flash from start to end that falls inside the open shutter's window (0 when it is not open). */
static double energy_inside(avr_cycle_count_t start, avr_cycle_count_t end)
{
    if (sim.cam_state != CAM_OPEN)
        return 0;
    avr_cycle_count_t open = sim.shutter_open_at;
    avr_cycle_count_t close = open + avr_usec_to_cycles(sim.avr, sim.cam.exposure_us);
    avr_cycle_count_t a = start > open ? start : open, b = end < close ? end : close;
    if (b <= a)
        return 0;
    return flash_energy((double)avr_cycles_to_usec(sim.avr, a - start), (double)avr_cycles_to_usec(sim.avr, b - start));
}

void camera_on_flash(int lamp, avr_cycle_count_t start, avr_cycle_count_t end)
{
    sim.flash_start[lamp] = start;
    sim.flash_end[lamp] = end;
    sim.exposure_energy[lamp] += energy_inside(start, end);
}

/* A second flash of the same lamp in the same exposure adds its light (fault double-flash). */
void camera_on_flash_extra(int lamp, avr_cycle_count_t start, avr_cycle_count_t end)
{
    sim.exposure_energy[lamp] += energy_inside(start, end);
}

void camera_on_quench(int lamp, avr_cycle_count_t end)
{
    sim.exposure_energy[lamp] += energy_inside(sim.flash_start[lamp], end)
                               - energy_inside(sim.flash_start[lamp], sim.flash_end[lamp]);
    sim.flash_end[lamp] = end;
}

void camera_on_quench_extra(int lamp, avr_cycle_count_t start, avr_cycle_count_t old_end, avr_cycle_count_t end)
{
    sim.exposure_energy[lamp] += energy_inside(start, end) - energy_inside(start, old_end);
}

void camera_init(void) { sim.cam_state = CAM_READY; }
