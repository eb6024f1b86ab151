/* Sequencer. Every frame goes WAIT_SAFE -> (FOCUS) -> WAIT_XSYNC -> CONFIRM -> report -> WAIT_NEXT or GAP.
 * The X-sync edge itself fires the lamp inside the port's capture interrupt; this code runs in the main loop,
 * arms the lamp beforehand and reads the captured times afterwards, so it needs no cycle-exact timing.
 * An ambient frame (lamp PROTO_NO_LAMP) runs the same way with the chain empty: the X-sync opens the gate on no
 * lamp, and the photodiode, which counts light from then on, must see none. */
#include "sequencer.h"
#include "crc16.h"
#include "elapsed.h"
#include "events.h"
#include "port.h"
#include "proto_gen.h"
#include "safety.h"

/* Shortest time the release line stays low between two shots. */
#define RELEASE_GAP_MS 10UL

struct seq_frame {
    uint8_t lamp;
    uint16_t pulse_us, xsync_timeout_ms, confirm_us;
};

static struct seq_frame frames[PROTO_MAX_FRAMES];
static uint8_t loaded[PROTO_MAX_FRAMES / 8];

static struct {
    uint8_t state, alarm, phase;
    uint16_t config_id, run_id;      /* configured sequence, and the one started last */
    uint8_t frame_count, trigger, pacing;
    uint16_t focus_lead_ms, release_ms, interval_ms;
    uint8_t cur, attempt;
    uint32_t t_phase, t_release, t_release_end;
    uint8_t release_held;
    uint8_t test_active;             /* a TEST_FIRE is in flight (uses frames[] slot-free state below) */
    struct seq_frame test;
} s;

static void emit_state(uint32_t now)
{
    uint32_t v[NF_STATE];
    v[F_STATE_STATE] = s.state;
    v[F_STATE_ALARM] = s.alarm;
    v[F_STATE_SEQ_ID] = s.run_id;
    v[F_STATE_FRAME] = s.cur;
    events_push(MSG_STATE, v, now);
}

static void lines_off(void)
{
    port_lamps_off();
    port_release(0, 0);
    s.release_held = 0;
    s.t_release_end = port_time_us();
}

void seq_init(uint32_t now_us)
{
    (void)now_us;
    lines_off();
    s.state = STATE_IDLE;
    s.alarm = ALARM_NONE;
    s.phase = PHASE_NONE;
    s.config_id = s.run_id = 0;
    s.frame_count = 0;
    s.cur = s.attempt = 0;
    s.test_active = 0;
    for (uint8_t i = 0; i < sizeof(loaded); i++)
        loaded[i] = 0;
}

void seq_view(struct seq_view *v)
{
    v->state = s.state;
    v->alarm = s.alarm;
    v->phase = s.phase;
    v->frame = s.cur;
    v->frame_count = s.frame_count;
    v->seq_id = s.state == STATE_IDLE ? s.config_id : s.run_id;
}

uint8_t seq_active(void) { return s.state == STATE_RUNNING || s.test_active; }

static uint8_t busy_error(uint16_t *detail)
{
    *detail = s.state;
    if (s.state == STATE_ALARM)
        return ERROR_ALARM_ACTIVE;
    if (s.state == STATE_RUNNING || s.test_active)
        return ERROR_BAD_STATE;
    return ERROR_NONE;
}

uint8_t seq_config(const uint32_t *v, uint16_t *detail)
{
    uint8_t err = busy_error(detail);
    if (err)
        return err;
    s.config_id = (uint16_t)v[F_SEQ_CONFIG_SEQ_ID];
    s.frame_count = (uint8_t)v[F_SEQ_CONFIG_FRAME_COUNT];
    s.trigger = (uint8_t)v[F_SEQ_CONFIG_TRIGGER];
    s.pacing = (uint8_t)v[F_SEQ_CONFIG_PACING];
    s.focus_lead_ms = (uint16_t)v[F_SEQ_CONFIG_FOCUS_LEAD_MS];
    s.release_ms = (uint16_t)v[F_SEQ_CONFIG_RELEASE_MS];
    s.interval_ms = (uint16_t)v[F_SEQ_CONFIG_INTERVAL_MS];
    for (uint8_t i = 0; i < sizeof(loaded); i++)
        loaded[i] = 0;
    s.state = STATE_IDLE;
    s.cur = 0;
    return ERROR_NONE;
}

/* Whether frames first .. first+count-1 may be loaded now: not while running, into a configured sequence, and
 * within its frame_count (RANGE, detail = frame_count; nothing is written). */
static uint8_t load_check(uint8_t first, uint8_t count, uint16_t *detail)
{
    uint8_t err = busy_error(detail);
    if (err)
        return err;
    if (s.frame_count == 0)
        return ERROR_NOT_LOADED;
    if ((uint16_t)first + count > s.frame_count) {
        *detail = s.frame_count;
        return ERROR_RANGE;
    }
    return ERROR_NONE;
}

static void store_frame(uint8_t i, uint8_t lamp, uint16_t pulse_us, uint16_t xsync_timeout_ms, uint16_t confirm_us)
{
    frames[i].lamp = lamp;
    frames[i].pulse_us = pulse_us;
    frames[i].xsync_timeout_ms = xsync_timeout_ms;
    frames[i].confirm_us = confirm_us;
    loaded[i >> 3] |= (uint8_t)(1 << (i & 7));
}

uint8_t seq_load_frame(const uint32_t *v, uint16_t *detail)
{
    uint8_t i = (uint8_t)v[F_SEQ_FRAME_INDEX];
    uint8_t err = load_check(i, 1, detail);
    if (!err)
        store_frame(i, (uint8_t)v[F_SEQ_FRAME_LAMP], (uint16_t)v[F_SEQ_FRAME_PULSE_US],
                    (uint16_t)v[F_SEQ_FRAME_XSYNC_TIMEOUT_MS], (uint16_t)v[F_SEQ_FRAME_CONFIRM_US]);
    return err;
}

uint8_t seq_load_lamps(const uint32_t *v, uint16_t *detail)
{
    uint8_t first = (uint8_t)v[F_SEQ_LAMPS_INDEX], count = (uint8_t)v[F_SEQ_LAMPS_COUNT];
    uint8_t err = load_check(first, count, detail);
    for (uint8_t k = 0; !err && k < count; k++)
        store_frame((uint8_t)(first + k), (uint8_t)v[F_SEQ_LAMPS_LAMP_0 + k], (uint16_t)v[F_SEQ_LAMPS_PULSE_US],
                    (uint16_t)v[F_SEQ_LAMPS_XSYNC_TIMEOUT_MS], (uint16_t)v[F_SEQ_LAMPS_CONFIRM_US]);
    return err;
}

uint8_t seq_load_ambient(const uint32_t *v, uint16_t *detail)
{
    uint8_t i = (uint8_t)v[F_SEQ_AMBIENT_INDEX];
    uint8_t err = load_check(i, 1, detail);
    if (!err)
        store_frame(i, PROTO_NO_LAMP, 0, (uint16_t)v[F_SEQ_AMBIENT_XSYNC_TIMEOUT_MS], (uint16_t)v[F_SEQ_AMBIENT_CONFIRM_US]);
    return err;
}

static uint8_t ambient(const struct seq_frame *f) { return f->lamp == PROTO_NO_LAMP; }

/* Arm the frame's lamp for the X-sync; an ambient frame's gate opens on the empty chain, for the shortest pulse. */
static void arm_frame(const struct seq_frame *f)
{
    if (ambient(f)) {
        port_lamps_off();
        port_fire_arm(PROTO_MIN_PULSE_US);
    } else {
        port_lamp_select(f->lamp);
        port_fire_arm(f->pulse_us);
    }
}

uint8_t seq_get_frame(uint8_t index, uint32_t *reply)
{
    if (index >= s.frame_count || !(loaded[index >> 3] & (1 << (index & 7))))
        return ERROR_NOT_LOADED;
    reply[F_FRAME_INFO_INDEX] = index;
    reply[F_FRAME_INFO_LAMP] = frames[index].lamp;
    reply[F_FRAME_INFO_PULSE_US] = frames[index].pulse_us;
    reply[F_FRAME_INFO_XSYNC_TIMEOUT_MS] = frames[index].xsync_timeout_ms;
    reply[F_FRAME_INFO_CONFIRM_US] = frames[index].confirm_us;
    return ERROR_NONE;
}

static uint8_t all_loaded(void)
{
    for (uint8_t i = 0; i < s.frame_count; i++)
        if (!(loaded[i >> 3] & (1 << (i & 7))))
            return 0;
    return s.frame_count > 0;
}

static uint16_t crc_u16(uint16_t crc, uint16_t v) { return crc16_update(crc16_update(crc, (uint8_t)v), (uint8_t)(v >> 8)); }

uint8_t seq_digest(uint32_t *reply)
{
    /* The digest bytes (PROTOCOL.md, section 8): the configuration as SEQ_CONFIG carries it, then each frame as
     * SEQ_FRAME does without its index; little-endian. */
    if (!all_loaded())
        return ERROR_NOT_LOADED;
    uint16_t crc = crc_u16(CRC16_INIT, s.config_id);
    crc = crc16_update(crc, s.frame_count);
    crc = crc16_update(crc, s.trigger);
    crc = crc16_update(crc, s.pacing);
    crc = crc_u16(crc, s.focus_lead_ms);
    crc = crc_u16(crc, s.release_ms);
    crc = crc_u16(crc, s.interval_ms);
    for (uint8_t i = 0; i < s.frame_count; i++) {
        crc = crc16_update(crc, frames[i].lamp);
        crc = crc_u16(crc, frames[i].pulse_us);
        crc = crc_u16(crc, frames[i].xsync_timeout_ms);
        crc = crc_u16(crc, frames[i].confirm_us);
    }
    reply[F_SEQ_DIGEST_SEQ_ID] = s.config_id;
    reply[F_SEQ_DIGEST_FRAME_COUNT] = s.frame_count;
    reply[F_SEQ_DIGEST_CRC] = crc;
    return ERROR_NONE;
}

static void begin_frame(uint32_t now)
{
    s.phase = PHASE_WAIT_SAFE;
    s.t_phase = now;
    port_sync_reset();
}

uint8_t seq_start(uint16_t seq_id, uint32_t now_us, uint16_t *detail)
{
    /* Idempotence: the sequence that is running, or has just finished, is never started twice. */
    if ((s.state == STATE_RUNNING || s.state == STATE_DONE) && seq_id == s.run_id)
        return ERROR_NONE;
    uint8_t err = busy_error(detail);
    if (err)
        return err;
    if (seq_id != s.config_id || !all_loaded())
        return ERROR_NOT_LOADED;
    if (!port_interlock_closed())
        return ERROR_INTERLOCK_OPEN;
    s.run_id = seq_id;
    s.state = STATE_RUNNING;
    s.cur = 0;
    s.attempt = 0;
    begin_frame(now_us);
    emit_state(now_us);
    return ERROR_NONE;
}

static void report(const struct seq_frame *f, uint8_t frame, uint8_t status, uint32_t now)
{
    struct sync_capture c;
    port_sync_read(&c);
    if (status == FRAME_STATUS_OK && ambient(f)) {
        if (!c.fired)
            status = FRAME_STATUS_NO_XSYNC;
        else if (c.confirm_count)
            status = FRAME_STATUS_STRAY_FLASH;
        else if (c.xsync_count > 1)
            status = FRAME_STATUS_DOUBLE_XSYNC;
    } else if (status == FRAME_STATUS_OK) {
        if (!c.fired)
            status = FRAME_STATUS_NO_XSYNC;
        else if (!(c.confirm_count && elapsed_us(c.t_confirm, c.t_fire) <= f->confirm_us))
            status = FRAME_STATUS_NO_FLASH;
        else if (c.confirm_count > 1)
            status = FRAME_STATUS_DOUBLE_FLASH;
        else if (c.xsync_count > 1)
            status = FRAME_STATUS_DOUBLE_XSYNC;
    }
    uint32_t v[NF_FRAME];
    v[F_FRAME_SEQ_ID] = frame == PROTO_TEST_FIRE_FRAME ? 0 : s.run_id;
    v[F_FRAME_FRAME] = frame;
    v[F_FRAME_LAMP] = f->lamp;
    v[F_FRAME_STATUS] = status;
    v[F_FRAME_ATTEMPT] = frame == PROTO_TEST_FIRE_FRAME ? 0 : s.attempt;
    v[F_FRAME_T_RELEASE] = s.t_release;
    v[F_FRAME_T_XSYNC] = c.xsync_count ? c.t_xsync : 0;
    v[F_FRAME_T_FIRE] = c.fired ? c.t_fire : 0;
    v[F_FRAME_T_CONFIRM] = c.confirm_count ? c.t_confirm : 0;
    v[F_FRAME_PULSE_US] = (c.fired && c.ended && !ambient(f)) ? elapsed_us(c.t_end, c.t_fire) : 0;
    v[F_FRAME_XSYNC_COUNT] = c.xsync_count;
    events_push(MSG_FRAME, v, now);
}

/* End the frame in flight (if any) with status, lamps off; used by abort and alarms. */
static void cut_short(uint8_t status, uint32_t now)
{
    lines_off();
    if (s.test_active) {
        report(&s.test, PROTO_TEST_FIRE_FRAME, status, now);
        s.test_active = 0;
    }
    if (s.state == STATE_RUNNING && s.phase != PHASE_WAIT_NEXT && s.phase != PHASE_GAP)
        report(&frames[s.cur], s.cur, status, now);
    s.phase = PHASE_NONE;
}

void seq_abort(uint32_t now_us)
{
    uint8_t was_running = s.state == STATE_RUNNING;
    cut_short(FRAME_STATUS_ABORTED, now_us);
    if (was_running) {
        s.state = STATE_ABORTED;
        emit_state(now_us);
    }
}

void seq_alarm(uint8_t alarm, uint32_t now_us)
{
    uint8_t status = alarm == ALARM_INTERLOCK ? FRAME_STATUS_INTERLOCK
                   : alarm == ALARM_HOST_TIMEOUT ? FRAME_STATUS_HOST_TIMEOUT : FRAME_STATUS_ABORTED;
    cut_short(status, now_us);
    s.state = STATE_ALARM;
    s.alarm = alarm;
    emit_state(now_us);
}

uint8_t seq_clear_alarm(uint32_t now_us)
{
    if (s.state != STATE_ALARM)
        return ERROR_NONE;
    if (s.alarm == ALARM_INTERLOCK && !port_interlock_closed())
        return ERROR_INTERLOCK_OPEN;
    s.state = STATE_IDLE;
    s.alarm = ALARM_NONE;
    emit_state(now_us);
    return ERROR_NONE;
}

static void poll_running(uint32_t now);

uint8_t seq_next(uint8_t frame, uint8_t action, uint32_t now_us, uint16_t *detail)
{
    *detail = s.cur;
    if (s.state == STATE_DONE && frame + 1 == s.frame_count && action == NEXT_ACTION_ADVANCE)
        return ERROR_NONE; /* the last NEXT, repeated */
    if (s.state != STATE_RUNNING || s.pacing != PACING_HOST_ACK) {
        *detail = s.state;
        return s.state == STATE_ALARM ? ERROR_ALARM_ACTIVE : ERROR_BAD_STATE;
    }
    if (frame < s.cur && action == NEXT_ACTION_ADVANCE)
        return ERROR_NONE; /* already advanced past it */
    if (frame != s.cur || s.phase != PHASE_WAIT_NEXT)
        return ERROR_STALE;
    if (action == NEXT_ACTION_REPEAT) {
        s.attempt++;
    } else {
        s.attempt = 0;
        if (++s.cur >= s.frame_count) {
            s.cur = s.frame_count - 1;
            s.state = STATE_DONE;
            s.phase = PHASE_NONE;
            emit_state(now_us);
            return ERROR_NONE;
        }
    }
    begin_frame(now_us);
    /* Released now, when it is safe to, rather than on the next pass of the main loop: that waited for this
     * NEXT's answer to be built and queued, 0.1-0.2 ms on every frame of a session. Not with the dome open: the
     * main loop's pass raises the interlock alarm first, as it would have before any release. */
    if (port_interlock_closed())
        poll_running(now_us);
    return ERROR_NONE;
}

uint8_t seq_test_fire(uint8_t lamp, uint16_t pulse_us, uint16_t confirm_us, uint32_t now_us, uint16_t *detail)
{
    uint8_t err = busy_error(detail), why;
    if (err)
        return err;
    if (!port_interlock_closed())
        return ERROR_INTERLOCK_OPEN;
    uint16_t wait = safety_wait_ms(lamp, now_us, &why);
    if (wait) {
        *detail = wait;
        return why;
    }
    if (events_free() < 1)
        return ERROR_EVENTS_FULL; /* the result could not be reported */
    s.test.lamp = lamp;
    s.test.pulse_us = pulse_us;
    s.test.confirm_us = confirm_us;
    s.test_active = 1;
    s.t_release = now_us;
    port_sync_reset();
    port_lamp_select(lamp);
    port_fire_now(pulse_us);
    safety_note_fire(lamp, now_us);
    return ERROR_NONE;
}

/* The confirm window is over and the pulse has ended: the frame can be judged. */
static uint8_t fire_settled(const struct seq_frame *f, const struct sync_capture *c, uint32_t now)
{
    uint16_t pulse = ambient(f) ? PROTO_MIN_PULSE_US : f->pulse_us;
    uint32_t wait = f->confirm_us > pulse ? f->confirm_us : pulse;
    return c->ended && elapsed_us(now, c->t_fire) >= wait;
}

static void frame_done(uint32_t now)
{
    port_lamps_off();
    if (s.pacing == PACING_HOST_ACK) {
        s.phase = PHASE_WAIT_NEXT;
        return;
    }
    if (s.cur + 1 >= s.frame_count) {
        s.state = STATE_DONE;
        s.phase = PHASE_NONE;
        emit_state(now);
        return;
    }
    s.phase = PHASE_GAP;
}

static void start_release(uint32_t now)
{
    /* The shutter first, then the lamp: it is loaded and armed during the camera's shutter lag (milliseconds; the
     * chain write takes 8 us, 0.8 ms in simavr), off the path from NEXT to the release. An X-sync before the
     * arming would find no lamp armed: a frame reported without its flash, never a stray one. Loaded here, not
     * before the focus lead: an ALL_OFF during the lead would clear the chain. */
    port_release(1, 1);
    s.release_held = 1;
    s.t_release = now;
    arm_frame(&frames[s.cur]);
    s.phase = PHASE_WAIT_XSYNC;
}

static void poll_running(uint32_t now)
{
    const struct seq_frame *f = &frames[s.cur];
    struct sync_capture c;
    uint8_t why;

    if (s.release_held && elapsed_us(now, s.t_release) >= s.release_ms * 1000UL) {
        port_release(0, 0);
        s.release_held = 0;
        s.t_release_end = now;
    }
    switch (s.phase) {
    case PHASE_WAIT_SAFE:
        /* Room for this frame's report and a state change, so a report can never be lost. (An ambient frame
         * fires no lamp: no safety wait.) */
        if ((!ambient(f) && safety_wait_ms(f->lamp, now, &why)) || events_free() < 2)
            return;
        /* The camera needs a fresh edge: the previous release must be over, and low for a moment. */
        if (s.trigger == TRIGGER_CONTROLLER &&
            (s.release_held || elapsed_us(now, s.t_release_end) < RELEASE_GAP_MS * 1000UL))
            return;
        port_sync_reset();
        if (s.trigger == TRIGGER_HOST) {
            uint32_t v[NF_ARMED];
            arm_frame(f); /* pre-load: the X-sync interrupt only has to open the gate */
            s.t_release = now;
            s.phase = PHASE_WAIT_XSYNC;
            v[F_ARMED_SEQ_ID] = s.run_id;
            v[F_ARMED_FRAME] = s.cur;
            v[F_ARMED_LAMP] = f->lamp;
            v[F_ARMED_ATTEMPT] = s.attempt;
            v[F_ARMED_T_ARMED] = now;
            events_push(MSG_ARMED, v, now);
        } else if (s.focus_lead_ms) {
            port_release(1, 0);
            s.t_phase = now;
            s.phase = PHASE_FOCUS;
        } else {
            start_release(now);
        }
        return;
    case PHASE_FOCUS:
        if (elapsed_us(now, s.t_phase) >= s.focus_lead_ms * 1000UL)
            start_release(now);
        return;
    case PHASE_WAIT_XSYNC:
        if (port_sync_fired()) {
            port_sync_read(&c);
            safety_note_fire(f->lamp, c.t_fire);
            s.phase = PHASE_CONFIRM;
        } else if (elapsed_us(now, s.t_release) >= f->xsync_timeout_ms * 1000UL) {
            port_lamps_off();
            report(f, s.cur, FRAME_STATUS_NO_XSYNC, now);
            frame_done(now);
        }
        return;
    case PHASE_CONFIRM:
        port_sync_read(&c);
        if (fire_settled(f, &c, now)) {
            report(f, s.cur, FRAME_STATUS_OK, now);
            frame_done(now);
        }
        return;
    case PHASE_GAP:
        if (elapsed_us(now, s.t_release) >= s.interval_ms * 1000UL) {
            s.cur++;
            s.attempt = 0;
            begin_frame(now);
        }
        return;
    default:
        return;
    }
}

void seq_poll(uint32_t now_us)
{
    if (s.test_active) {
        struct sync_capture c;
        port_sync_read(&c);
        if (fire_settled(&s.test, &c, now_us)) {
            report(&s.test, PROTO_TEST_FIRE_FRAME, FRAME_STATUS_OK, now_us);
            port_lamps_off();
            s.test_active = 0;
        }
    }
    if (s.state == STATE_RUNNING)
        poll_running(now_us);
}
