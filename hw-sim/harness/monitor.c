/* Safety monitor's view of the link: decodes both directions (with the firmware core's own frame decoder) to
 * know when a lamp may be lit at all: while a sequence runs, or just after a TEST_FIRE command.
 * Host bytes are decoded as the controller received them (after any injected noise). A received SEQ_START means
 * a sequence may be starting, until the controller's STATE event or its refusal says otherwise: the STATE event
 * can wait behind retransmitted events in the UART for longer than the camera takes to fire the first lamp.
 * The controller resends every unacknowledged event, byte for byte, every EVENT_RETRY_MS: a resent BOOT or an older
 * STATE is history, not news, so events are told apart by their event number and BOOT by its boot_id. */
#include "sim.h"
#include "frame.h"
#include "sim_time.h"

static struct frame_rx from_host, to_host;
static int running, start_pending;
static int last_state_event = -1; /* event number of the newest STATE seen since the last boot, -1: none */
static long boot_id = -1;          /* boot_id of the last BOOT event seen, -1: none yet */
static avr_cycle_count_t test_fire_at;
static int test_fire_seen;

static void host_frame(const uint8_t *f, uint8_t len)
{
    if (len < FRAME_MIN)
        return;
    if (f[1] == MSG_TEST_FIRE) {
        test_fire_seen = 1;
        test_fire_at = sim.avr->cycle;
    } else if (f[1] == MSG_SEQ_START) {
        start_pending = 1;
    } else if (f[1] == MSG_NEXT) {
        /* When the host's NEXT reached the controller's UART (its bytes then take 20 us each to come in, at 500 kbaud): the
         * benchmark measures from here to the release it leads to. */
        trace_event("\"ev\":\"next_in\",\"frame\":%d", len > FRAME_MIN ? f[2] : -1);
    }
}

/* Event numbers wrap at 255 and at most EVENTS_QUEUE of them are ever pending, so "newer" is a short step ahead. */
static int is_newer_event(uint8_t seq, int last)
{
    return last < 0 || (uint8_t)(seq - (uint8_t)last) - 1u < 128u;
}

static void controller_frame(const uint8_t *f, uint8_t len)
{
    if (len >= FRAME_MIN + 1 && f[1] == MSG_STATE && is_newer_event(f[0], last_state_event)) {
        last_state_event = f[0];
        running = f[2] == STATE_RUNNING;
        start_pending = 0;
    }
    if (len >= FRAME_MIN + 1 && f[1] == MSG_ERROR && f[2] == MSG_SEQ_START)
        start_pending = 0; /* refused: it never started */
    if (len >= FRAME_MIN + 4 && f[1] == MSG_BOOT) {
        long id = f[4] | (long)f[5] << 8;
        if (id != boot_id) { /* a new boot, not a resend of the one already seen */
            boot_id = id;
            running = start_pending = 0;
            last_state_event = -1;
        }
    }
}

void monitor_from_host(uint8_t b)
{
    if (frame_rx_byte(&from_host, b) == FRAME_READY)
        host_frame(from_host.frame, from_host.frame_len);
}

void monitor_to_host(uint8_t b)
{
    if (frame_rx_byte(&to_host, b) == FRAME_READY)
        controller_frame(to_host.frame, to_host.frame_len);
}

/* A lamp switched on: allowed in a running sequence, or within 20 ms of a TEST_FIRE command. */
void monitor_lamp_on(int lamp)
{
    int test_fire = test_fire_seen && sim.avr->cycle - test_fire_at < avr_usec_to_cycles(sim.avr, 20000);
    if (!running && !start_pending && !test_fire)
        violation("lamp %d lit outside a sequence and not by a test fire", lamp);
}

void monitor_reset(void)
{
    running = start_pending = 0;
    last_state_event = -1;
    frame_rx_init(&from_host);
    frame_rx_init(&to_host);
}
