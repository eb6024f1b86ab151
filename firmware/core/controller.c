/* Link layer and dispatcher: frames in, duplicate detection by sequence number, commands to handlers,
 * replies out; plus the checks that run on every pass of the main loop whatever the host does. */
#include "controller.h"
#include "elapsed.h"
#include "events.h"
#include "frame.h"
#include "modlight.h"
#include "port.h"
#include "proto.h"
#include "safety.h"
#include "sequencer.h"
#include "settings.h"

/* Forced-off margin above the longest allowed pulse before PULSE_OVERRUN is raised. */
#define PULSE_OVERRUN_MARGIN_US 500UL

static struct frame_rx rx;
static uint8_t reset_cause;
static uint16_t boot_id;
static uint8_t have_last;       /* a reply is cached for last_seq */
static uint8_t last_seq;
static uint8_t last_reply[FRAME_WIRE_MAX];
static uint8_t last_reply_len;
static uint32_t t_host;          /* last valid frame from the host */

static void send_reply(uint8_t seq, uint8_t msg_id, const uint32_t *values, uint8_t cache)
{
    uint8_t payload[PROTO_MAX_PAYLOAD], wire[FRAME_WIRE_MAX];
    uint8_t n = proto_pack(proto_find(msg_id), values, payload);
    uint8_t len = frame_encode(seq, msg_id, payload, n, wire);
    port_serial_write(wire, len);
    if (cache) {
        for (uint8_t i = 0; i < len; i++)
            last_reply[i] = wire[i];
        last_reply_len = len;
        last_seq = seq;
        have_last = 1;
    }
}

static void send_error(uint8_t seq, uint8_t cmd, uint8_t code, uint8_t field, uint16_t detail, uint8_t cache)
{
    uint32_t v[NF_ERROR];
    v[F_ERROR_CMD] = cmd;
    v[F_ERROR_CODE] = code;
    v[F_ERROR_FIELD] = field;
    v[F_ERROR_DETAIL] = detail;
    send_reply(seq, MSG_ERROR, v, cache);
}

static void reply_identity(uint8_t seq)
{
    uint32_t v[NF_IDENTITY];
    v[F_IDENTITY_PROTO] = PROTO_VERSION;
    v[F_IDENTITY_FW_MAJOR] = FW_VERSION_MAJOR;
    v[F_IDENTITY_FW_MINOR] = FW_VERSION_MINOR;
    v[F_IDENTITY_FW_PATCH] = FW_VERSION_PATCH;
    v[F_IDENTITY_BUILD_ID] = FW_BUILD_ID;
    v[F_IDENTITY_BOARD_ID] = settings_get(SETTING_BOARD_ID);
    v[F_IDENTITY_LAMP_COUNT] = PROTO_LAMP_COUNT;
    v[F_IDENTITY_MAX_FRAMES] = PROTO_MAX_FRAMES;
    v[F_IDENTITY_RESET_CAUSE] = reset_cause;
    v[F_IDENTITY_MAX_PULSE_US] = PROTO_MAX_PULSE_US;
    v[F_IDENTITY_EVENT_SEQ] = events_oldest_seq();
    v[F_IDENTITY_BOOT_ID] = boot_id;
    send_reply(seq, MSG_IDENTITY, v, 1);
}

static void reply_status(uint8_t seq, uint32_t now)
{
    struct seq_view sv;
    uint32_t v[NF_STATUS_REPLY];
    seq_view(&sv);
    v[F_STATUS_REPLY_STATE] = sv.state;
    v[F_STATUS_REPLY_ALARM] = sv.alarm;
    v[F_STATUS_REPLY_SEQ_ID] = sv.seq_id;
    v[F_STATUS_REPLY_FRAME] = sv.frame;
    v[F_STATUS_REPLY_FRAME_COUNT] = sv.frame_count;
    v[F_STATUS_REPLY_PHASE] = sv.phase;
    v[F_STATUS_REPLY_INTERLOCK_CLOSED] = port_interlock_closed();
    v[F_STATUS_REPLY_TIME_US] = now;
    v[F_STATUS_REPLY_EVENTS_PENDING] = events_pending();
    send_reply(seq, MSG_STATUS_REPLY, v, 1);
}

static void reply_setting(uint8_t seq, uint8_t key)
{
    uint32_t v[NF_SETTING];
    v[F_SETTING_KEY] = key;
    v[F_SETTING_VALUE] = settings_get(key);
    send_reply(seq, MSG_SETTING, v, 1);
}

/* Whether the modelling light may be turned on now: never in a sequence or an alarm, nor with the dome open when
 * MODLIGHT_INTERLOCK says so. */
static uint8_t modlight_allowed(uint16_t *detail)
{
    struct seq_view sv;
    seq_view(&sv);
    if (sv.state == STATE_RUNNING) {
        *detail = sv.state;
        return ERROR_BAD_STATE;
    }
    if (sv.state == STATE_ALARM)
        return ERROR_ALARM_ACTIVE;
    if (settings_get(SETTING_MODLIGHT_INTERLOCK) && !port_interlock_closed())
        return ERROR_INTERLOCK_OPEN;
    return ERROR_NONE;
}

static void execute(uint8_t seq, uint8_t cmd, const uint32_t *v, uint32_t now)
{
    uint8_t err = ERROR_NONE, field = PROTO_NO_FIELD;
    uint16_t detail = 0;
    uint32_t reply[PROTO_MAX_REPLY_FIELDS];

    switch (cmd) {
    case MSG_IDENTIFY:
        reply_identity(seq);
        return;
    case MSG_STATUS:
        reply_status(seq, now);
        return;
    case MSG_SEQ_CONFIG:
        err = seq_config(v, &detail);
        break;
    case MSG_SEQ_FRAME:
        err = seq_load_frame(v, &detail);
        if (err == ERROR_RANGE)
            field = F_SEQ_FRAME_INDEX;
        break;
    case MSG_SEQ_LAMPS:
        err = seq_load_lamps(v, &detail);
        if (err == ERROR_RANGE)
            field = F_SEQ_LAMPS_COUNT;
        break;
    case MSG_SEQ_AMBIENT:
        err = seq_load_ambient(v, &detail);
        if (err == ERROR_RANGE)
            field = F_SEQ_AMBIENT_INDEX;
        break;
    case MSG_SEQ_START:
        modlight_off(MODLIGHT_CAUSE_SEQUENCE, now); /* before the first release, even if the start is refused */
        err = seq_start((uint16_t)v[F_SEQ_START_SEQ_ID], now, &detail);
        break;
    case MSG_NEXT:
        err = seq_next((uint8_t)v[F_NEXT_FRAME], (uint8_t)v[F_NEXT_ACTION], now, &detail);
        break;
    case MSG_ABORT:
        seq_abort(now);
        break;
    case MSG_TEST_FIRE:
        modlight_off(MODLIGHT_CAUSE_TEST_FIRE, now);
        err = seq_test_fire((uint8_t)v[F_TEST_FIRE_LAMP], (uint16_t)v[F_TEST_FIRE_PULSE_US],
                            (uint16_t)v[F_TEST_FIRE_CONFIRM_US], now, &detail);
        break;
    case MSG_ALL_OFF:
        port_lamps_off();
        break;
    case MSG_GET_SETTING:
        reply_setting(seq, (uint8_t)v[F_GET_SETTING_KEY]);
        return;
    case MSG_SET_SETTING:
        err = settings_set((uint8_t)v[F_SET_SETTING_KEY], v[F_SET_SETTING_VALUE]);
        if (err) {
            field = F_SET_SETTING_VALUE;
            break;
        }
        reply_setting(seq, (uint8_t)v[F_SET_SETTING_KEY]);
        return;
    case MSG_SAVE_SETTINGS:
        err = settings_save();
        break;
    case MSG_DEFAULT_SETTINGS:
        settings_defaults();
        break;
    case MSG_EVENT_ACK:
        events_ack((uint8_t)v[F_EVENT_ACK_EVENT_SEQ]);
        break;
    case MSG_CLEAR_ALARM:
        err = seq_clear_alarm(now);
        break;
    case MSG_GET_FRAME:
        err = seq_get_frame((uint8_t)v[F_GET_FRAME_INDEX], reply);
        if (!err) {
            send_reply(seq, MSG_FRAME_INFO, reply, 1);
            return;
        }
        break;
    case MSG_GET_SEQ_DIGEST:
        err = seq_digest(reply);
        if (!err) {
            send_reply(seq, MSG_SEQ_DIGEST, reply, 1);
            return;
        }
        break;
    case MSG_MODLIGHT:
        if (v[F_MODLIGHT_LEVEL]) {
            err = modlight_allowed(&detail);
            if (err)
                break;
        }
        modlight_set((uint8_t)v[F_MODLIGHT_LEVEL], now);
        /* the reply is the state: */
        /* fall through */
    case MSG_GET_MODLIGHT:
        modlight_state(now, reply);
        send_reply(seq, MSG_MODLIGHT_STATE, reply, 1);
        return;
    default:
        err = ERROR_UNKNOWN_MSG;
        break;
    }
    if (err) {
        send_error(seq, cmd, err, field, detail, 1);
        return;
    }
    reply[F_OK_CMD] = cmd;
    send_reply(seq, MSG_OK, reply, 1);
}

static void handle_frame(const uint8_t *f, uint8_t len, uint32_t now)
{
    uint8_t seq = f[0], cmd = f[1], bad_field;
    uint32_t v[PROTO_MAX_FIELDS];

    t_host = now;
    /* A repeated sequence number is a retransmission: answer it again, do it not again. */
    if (cmd != MSG_IDENTIFY && have_last && seq == last_seq) {
        port_serial_write(last_reply, last_reply_len);
        return;
    }
    int8_t idx = proto_find(cmd);
    if (idx < 0 || proto_kind(idx) != PK_COMMAND) {
        send_error(seq, cmd, ERROR_UNKNOWN_MSG, PROTO_NO_FIELD, 0, 1);
        return;
    }
    uint8_t err = proto_unpack(idx, f + FRAME_HEADER, (uint8_t)(len - FRAME_MIN), v, &bad_field);
    if (err) {
        send_error(seq, cmd, err, bad_field, 0, 1);
        return;
    }
    execute(seq, cmd, v, now);
}

void controller_init(uint8_t cause)
{
    uint32_t now = port_time_us();
    reset_cause = cause;
    have_last = 0;
    frame_rx_init(&rx);
    settings_load();
    boot_id = settings_count_boot();
    safety_init(now);
    events_init(now);
    modlight_init();
    seq_init(now);
    t_host = now;
    uint32_t v[NF_BOOT];
    v[F_BOOT_RESET_CAUSE] = cause;
    v[F_BOOT_PROTO] = PROTO_VERSION;
    v[F_BOOT_BOOT_ID] = boot_id;
    events_push(MSG_BOOT, v, now);
}

void controller_rx(uint8_t byte)
{
    enum frame_result r = frame_rx_byte(&rx, byte);
    if (r == FRAME_READY)
        handle_frame(rx.frame, rx.frame_len, port_time_us());
    else if (r == FRAME_BAD || r == FRAME_BAD_CRC)
        /* Not cached: the sequence number of a damaged frame cannot be trusted. The host takes it as a NAK. */
        send_error(0, 0, r == FRAME_BAD ? ERROR_BAD_FRAME : ERROR_BAD_CRC, PROTO_NO_FIELD, 0, 0);
}

void controller_poll(void)
{
    uint32_t now = port_time_us();
    /* Static, not on the stack: GCC sets a frame this size up with interrupts off for two instructions, and this
     * runs on every pass of the main loop (an X-sync edge that met them waited half a microsecond more). */
    static struct sync_capture c;
    static struct seq_view sv;

    port_watchdog_kick();
    /* Last line of defence behind the port's hardware pulse timer. */
    port_sync_read(&c);
    if (port_outputs_on() && c.fired && elapsed_us(now, c.t_fire) > PROTO_MAX_PULSE_US + PULSE_OVERRUN_MARGIN_US)
        seq_alarm(ALARM_PULSE_OVERRUN, now);
    uint8_t closed = port_interlock_closed();
    if (!closed && seq_active())
        seq_alarm(ALARM_INTERLOCK, now);
    else if (!closed && port_outputs_on())
        port_lamps_off();
    seq_view(&sv);
    /* The modelling light never lights an exposure: off in any sequence (SEQ_START already turned it off), in an
     * alarm, and with the dome open if so configured. */
    if (modlight_level()) {
        if (sv.state == STATE_RUNNING)
            modlight_off(MODLIGHT_CAUSE_SEQUENCE, now);
        else if (sv.state == STATE_ALARM)
            modlight_off(MODLIGHT_CAUSE_ALARM, now);
        else if (!closed && settings_get(SETTING_MODLIGHT_INTERLOCK))
            modlight_off(MODLIGHT_CAUSE_INTERLOCK, now);
        modlight_poll(now);
    }
    if (sv.state == STATE_RUNNING && elapsed_us(now, t_host) > settings_get(SETTING_HOST_TIMEOUT_MS) * 1000UL)
        seq_alarm(ALARM_HOST_TIMEOUT, now);
    safety_poll(now);
    seq_poll(now);
    events_poll(now);
    port_led(sv.state == STATE_RUNNING || (now >> 19) & 1); /* steady while running, slow blink idle */
}
