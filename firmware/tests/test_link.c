/* The host link: shared vectors, duplicate detection, event delivery, settings, safety limits. */
#include <stdarg.h>
#include <stddef.h>
#include <setjmp.h>
#include <stdint.h>
#include <string.h>
#include <cmocka.h>
#include "cobs.h"
#include "crc16.h"
#include "fake_port.h"
#include "frame.h"
#include "host_sim.h"
#include "proto.h"
#include "vectors.h"
#include "controller.h"

static struct vec vecs[128];
static int nvecs;

static int field_index(int8_t idx, const char *name)
{
    uint8_t first = proto_msgs[idx].first_field;
    for (uint8_t f = 0; f < proto_msgs[idx].nfields; f++)
        if (!strcmp(proto_field_names[first + f], name))
            return f;
    return -1;
}

static int8_t msg_by_name(const char *name)
{
    for (int8_t i = 0; i < PROTO_NMSGS; i++)
        if (!strcmp(proto_msg_names[i], name))
            return i;
    return -1;
}

static void test_vectors_load(void **state)
{
    (void)state;
    nvecs = vectors_load(vecs, 128);
    assert_true(nvecs > 30);
}

static void test_vectors_crc_and_cobs(void **state)
{
    (void)state;
    int checked = 0;
    for (int i = 0; i < nvecs; i++) {
        struct vec *v = &vecs[i];
        if (v->crc >= 0) {
            assert_int_equal(crc16(v->crc_input, (uint16_t)v->crc_input_len), v->crc);
            checked++;
        }
        if (v->raw_len) {
            uint8_t enc[VEC_BYTES], dec[VEC_BYTES];
            uint16_t n = cobs_encode(v->raw, (uint16_t)v->raw_len, enc);
            assert_int_equal(n, v->encoded_len);
            assert_memory_equal(enc, v->encoded, n);
            assert_int_equal(cobs_decode(v->encoded, (uint16_t)v->encoded_len, dec), (int)v->raw_len);
            assert_memory_equal(dec, v->raw, v->raw_len);
            checked++;
        }
    }
    assert_int_equal(checked, 7);
}

static void test_vectors_frames_decode_and_encode(void **state)
{
    (void)state;
    int checked = 0;
    for (int i = 0; i < nvecs; i++) {
        struct vec *v = &vecs[i];
        if (!v->wire_len || !v->expect[0])
            continue;
        struct frame_rx rx;
        enum frame_result last = FRAME_NONE;
        frame_rx_init(&rx);
        for (uint32_t b = 0; b < v->wire_len; b++) {
            enum frame_result r = frame_rx_byte(&rx, v->wire[b]);
            if (r != FRAME_NONE)
                last = r;
        }
        const char *got = last == FRAME_READY ? "READY" : last == FRAME_BAD ? "BAD_FRAME"
                        : last == FRAME_BAD_CRC ? "BAD_CRC" : "NONE";
        if (strcmp(got, v->expect))
            fail_msg("vector %s: receiver says %s, vector says %s", v->name, got, v->expect);
        checked++;
        if (last != FRAME_READY || !v->msg[0])
            continue;
        int8_t idx = msg_by_name(v->msg);
        assert_true(idx >= 0);
        assert_int_equal(rx.frame[0], v->seq);
        assert_int_equal(rx.frame[1], proto_msgs[idx].id);
        uint32_t values[PROTO_MAX_FIELDS];
        uint8_t bad;
        assert_int_equal(proto_unpack(idx, rx.frame + 2, (uint8_t)(rx.frame_len - 4), values, &bad), ERROR_NONE);
        assert_int_equal(v->nfields, proto_msgs[idx].nfields);
        for (int f = 0; f < v->nfields; f++) {
            int fi = field_index(idx, v->field_name[f]);
            assert_true(fi >= 0);
            assert_int_equal(values[fi], v->field_value[f]);
        }
        uint8_t payload[PROTO_MAX_PAYLOAD], wire[FRAME_WIRE_MAX];
        uint8_t n = proto_pack(idx, values, payload);
        uint8_t len = frame_encode((uint8_t)v->seq, proto_msgs[idx].id, payload, n, wire);
        assert_int_equal(len, v->wire_len);
        assert_memory_equal(wire, v->wire, len);
    }
    assert_true(checked > 30);
}

static void test_vectors_firmware_replies(void **state)
{
    (void)state;
    int checked = 0;
    for (int i = 0; i < nvecs; i++) {
        struct vec *v = &vecs[i];
        if (!v->wire_len || !v->expect[0])
            continue;
        host_reset();
        uint32_t before = fake.out_len;
        fake_rx(v->wire, v->wire_len);
        uint32_t n = fake.out_len - before;
        if (v->reply_len) {
            if (n != v->reply_len || memcmp(&fake.out[before], v->reply, n))
                fail_msg("vector %s: firmware reply differs from the vector", v->name);
            checked++;
        } else if (!strcmp(v->expect, "NONE")) {
            assert_int_equal(n, 0);
        }
        /* a refused command changes nothing */
        if (v->error[0]) {
            struct hmsg st = host_call(MSG_STATUS, NULL);
            assert_int_equal(st.v[F_STATUS_REPLY_STATE], STATE_IDLE);
            assert_int_equal(st.v[F_STATUS_REPLY_FRAME_COUNT], 0);
            assert_int_equal(fake.nfires, 0);
        }
    }
    assert_true(checked >= 20);
}

static void test_vectors_stream_resync(void **state)
{
    (void)state;
    int checked = 0;
    for (int i = 0; i < nvecs; i++) {
        struct vec *v = &vecs[i];
        if (v->frames < 0)
            continue;
        struct frame_rx rx;
        int frames = 0, errors = 0;
        frame_rx_init(&rx);
        for (uint32_t b = 0; b < v->wire_len; b++) {
            enum frame_result r = frame_rx_byte(&rx, v->wire[b]);
            frames += r == FRAME_READY;
            errors += r == FRAME_BAD || r == FRAME_BAD_CRC;
        }
        assert_int_equal(frames, v->frames);
        assert_int_equal(errors, v->errors);
        checked++;
    }
    assert_int_equal(checked, 1);
}

static int setup(void **state)
{
    (void)state;
    host_reset();
    return 0;
}

static void send_frame(uint8_t seq, uint8_t id, const uint32_t *v, uint8_t *wire, uint8_t *len)
{
    uint8_t payload[PROTO_MAX_PAYLOAD];
    int8_t idx = proto_find(id);
    *len = frame_encode(seq, id, payload, proto_pack(idx, v, payload), wire);
}

static void test_duplicate_seq_is_answered_not_executed(void **state)
{
    (void)state;
    uint8_t wire[FRAME_WIRE_MAX], len;
    struct hmsg r1[4], r2[4];
    uint32_t tf[NF_TEST_FIRE] = {7, 200, 1000};
    host.auto_ack = 0; /* stop-and-wait: nothing else is sent while a command is outstanding */
    send_frame(50, MSG_TEST_FIRE, tf, wire, &len);
    assert_int_equal(host_raw(wire, len, r1, 4), 1);
    fake_run(5000, 10);
    assert_int_equal(host_raw(wire, len, r2, 4), 1); /* the host's retransmission of the same frame */
    assert_int_equal(r1[0].id, MSG_OK);
    assert_int_equal(r2[0].seq, 50);
    assert_int_equal(r2[0].id, MSG_OK);
    assert_int_equal(r2[0].v[F_OK_CMD], MSG_TEST_FIRE);
    fake_run(10000, 10);
    assert_int_equal(fake.nfires, 1);
    assert_int_equal(host_count_events(MSG_FRAME), 1);
}

static void test_identify_always_runs_and_resets_dedup(void **state)
{
    (void)state;
    uint8_t wire[FRAME_WIRE_MAX], len;
    struct hmsg r[4];
    send_frame(5, MSG_IDENTIFY, NULL, wire, &len);
    assert_int_equal(host_raw(wire, len, r, 4), 1);
    assert_int_equal(r[0].id, MSG_IDENTITY);
    assert_int_equal(r[0].v[F_IDENTITY_LAMP_COUNT], 64);
    assert_int_equal(r[0].v[F_IDENTITY_RESET_CAUSE], RESET_CAUSE_POWER_ON);
    assert_int_equal(r[0].v[F_IDENTITY_EVENT_SEQ], 1); /* BOOT (seq 0) was acknowledged */
    /* A new host process starting again at seq 5: IDENTIFY is executed, then seq 6 is new. */
    uint32_t v[1] = {SETTING_HOST_TIMEOUT_MS};
    send_frame(6, MSG_GET_SETTING, v, wire, &len);
    host_raw(wire, len, r, 4);
    send_frame(5, MSG_IDENTIFY, NULL, wire, &len);
    assert_int_equal(host_raw(wire, len, r, 4), 1);
    assert_int_equal(r[0].id, MSG_IDENTITY);
    send_frame(6, MSG_ALL_OFF, NULL, wire, &len);
    assert_int_equal(host_raw(wire, len, r, 4), 1);
    assert_int_equal(r[0].id, MSG_OK); /* not the cached SETTING reply of the old seq 6 */
}

static void test_events_retransmitted_until_acked(void **state)
{
    (void)state;
    host.auto_ack = 0;
    uint32_t tf[NF_TEST_FIRE] = {3, 200, 1000};
    assert_int_equal(host_call(MSG_TEST_FIRE, tf).id, MSG_OK);
    fake_run(2000, 10);
    host_pump();
    assert_int_equal(host_count_events(MSG_FRAME), 1);
    fake_run(350000, 100); /* EVENT_RETRY_MS = 100 */
    host_pump();
    assert_int_equal(host.repeats, 3);
    assert_int_equal(host_count_events(MSG_FRAME), 1); /* retransmissions are recognised as such */
    struct hmsg st = host_call(MSG_STATUS, NULL);
    assert_int_equal(st.v[F_STATUS_REPLY_EVENTS_PENDING], 1);
    uint32_t ack[1] = {host.events[host.nevents - 1].seq};
    host_call(MSG_EVENT_ACK, ack);
    st = host_call(MSG_STATUS, NULL);
    assert_int_equal(st.v[F_STATUS_REPLY_EVENTS_PENDING], 0);
    uint32_t sent = fake.out_len;
    fake_run(300000, 100);
    assert_int_equal(fake.out_len, sent);
}

static void test_bad_crc_is_nacked_and_changes_nothing(void **state)
{
    (void)state;
    uint8_t wire[FRAME_WIRE_MAX], len;
    struct hmsg r[4];
    uint32_t tf[NF_TEST_FIRE] = {9, 200, 1000};
    send_frame(60, MSG_TEST_FIRE, tf, wire, &len);
    wire[3] ^= 0x10;
    assert_int_equal(host_raw(wire, len, r, 4), 1);
    assert_int_equal(r[0].id, MSG_ERROR);
    assert_int_equal(r[0].seq, 0);
    assert_int_equal(r[0].v[F_ERROR_CODE], ERROR_BAD_CRC);
    fake_run(10000, 10);
    assert_int_equal(fake.nfires, 0);
    wire[3] ^= 0x10; /* the retransmission, intact, is then executed (seq 60 was never seen) */
    assert_int_equal(host_raw(wire, len, r, 4), 1);
    assert_int_equal(r[0].id, MSG_OK);
    fake_run(10000, 10);
    assert_int_equal(fake.nfires, 1);
}

static void test_refire_interval_enforced(void **state)
{
    (void)state;
    uint32_t tf[NF_TEST_FIRE] = {12, 200, 1000};
    assert_int_equal(host_call(MSG_TEST_FIRE, tf).id, MSG_OK);
    fake_run(300000, 100);
    struct hmsg r = host_call(MSG_TEST_FIRE, tf);
    assert_int_equal(r.id, MSG_ERROR);
    assert_int_equal(r.v[F_ERROR_CODE], ERROR_SAFETY_REFIRE);
    assert_in_range(r.v[F_ERROR_DETAIL], 690, 710); /* 1000 ms interval, 300 ms gone */
    fake_run(710000, 100);
    assert_int_equal(host_call(MSG_TEST_FIRE, tf).id, MSG_OK);
    fake_run(5000, 10);
    assert_int_equal(fake.nfires, 2);
    /* and in a sequence the same lamp twice is delayed, not refused */
    uint32_t c[NF_SEQ_CONFIG] = {1, 2, TRIGGER_CONTROLLER, PACING_FREE_RUN, 0, 20, 0};
    host_call(MSG_SEQ_CONFIG, c);
    for (uint32_t i = 0; i < 2; i++) {
        uint32_t f[NF_SEQ_FRAME] = {i, 30, 200, 500, 1000};
        host_call(MSG_SEQ_FRAME, f);
    }
    fake.cam.enabled = 1;
    uint32_t s[1] = {1};
    host_call(MSG_SEQ_START, s);
    fake_run(3000000, 50);
    host_pump();
    assert_int_equal(fake.nfires, 4);
    assert_true(fake.fires[3].t_on - fake.fires[2].t_on >= 1000000);
}

static void test_fire_records_go_before_their_elapsed_time_wraps(void **state)
{
    (void)state;
    /* Fire times are u32 microseconds: 71.6 minutes after a fire its elapsed time reads small again. The record
     * must be gone by then, or the lamp would be refused as fired a moment ago. safety_poll looks at one lamp a
     * pass, so every lamp's record is dropped within 64 passes once its interval is over. */
    const uint32_t lamps[3] = {0, 37, 63};
    for (int i = 0; i < 3; i++) {
        uint32_t tf[NF_TEST_FIRE] = {lamps[i], 100, 500};
        assert_int_equal(host_call(MSG_TEST_FIRE, tf).id, MSG_OK);
        fake_run(2000, 10);
    }
    uint32_t t_first = fake.fires[0].t_on;
    fake.now += 1000000;              /* the 1 s re-fire interval over, no pass of the main loop meanwhile */
    fake_run(64 * 1000, 1000);        /* then exactly 64 passes */
    fake.now = t_first + 500000;      /* 2^32 us later, 0.5 s after the first fire as the u32 clock reads it */
    for (int i = 0; i < 3; i++) {
        uint32_t tf[NF_TEST_FIRE] = {lamps[i], 100, 500};
        struct hmsg r = host_call(MSG_TEST_FIRE, tf);
        assert_int_equal(r.id, MSG_OK);
        fake_run(2000, 10);
    }
    assert_int_equal(fake.nfires, 6);
}

static void test_crc_equals_the_bitwise_division(void **state)
{
    (void)state;
    /* crc16_update folds the eight shift steps into one: the same as the bit-by-bit loop for every input. */
    for (uint32_t crc = 0; crc < 65536; crc++)
        for (uint32_t b = 0; b < 256; b++) {
            uint16_t want = (uint16_t)(crc ^ (b << 8));
            for (int i = 0; i < 8; i++)
                want = (want & 0x8000u) ? (uint16_t)((want << 1) ^ 0x1021u) : (uint16_t)(want << 1);
            if (crc16_update((uint16_t)crc, (uint8_t)b) != want)
                fail_msg("crc %04X byte %02X: %04X, the bitwise division gives %04X", crc, b,
                         crc16_update((uint16_t)crc, (uint8_t)b), want);
        }
    assert_int_equal(crc16((const uint8_t *)"123456789", 9), 0x29B1); /* the standard check value */
}

static void test_duty_budget_enforced(void **state)
{
    (void)state;
    uint32_t burst[2] = {SETTING_DUTY_BURST, 3}, refill[2] = {SETTING_DUTY_REFILL_MS, 500};
    host_call(MSG_SET_SETTING, burst);
    host_call(MSG_SET_SETTING, refill);
    /* the bucket was full at boot with the old size; spend until empty */
    int fired = 0;
    for (uint32_t lamp = 0; lamp < 10; lamp++) {
        uint32_t tf[NF_TEST_FIRE] = {lamp, 100, 500};
        struct hmsg r = host_call(MSG_TEST_FIRE, tf);
        fake_run(2000, 10);
        if (r.id == MSG_OK)
            fired++;
        else {
            assert_int_equal(r.v[F_ERROR_CODE], ERROR_SAFETY_DUTY);
            break;
        }
    }
    assert_int_equal(fired, 3);
    fake_run(500000, 100);
    uint32_t tf[NF_TEST_FIRE] = {20, 100, 500};
    assert_int_equal(host_call(MSG_TEST_FIRE, tf).id, MSG_OK);
}

static void test_pulse_never_longer_than_asked_or_max(void **state)
{
    (void)state;
    fake.stuck_gate = 1; /* the hardware timer fails to end the pulse */
    uint32_t tf[NF_TEST_FIRE] = {1, 10000, 1000};
    host_call(MSG_TEST_FIRE, tf);
    fake_run(20000, 10);
    assert_int_equal(fake.gate_on, 0);
    assert_true(fake.fires[0].t_off - fake.fires[0].t_on <= PROTO_MAX_PULSE_US + 600);
    struct hmsg st = host_call(MSG_STATUS, NULL);
    assert_int_equal(st.v[F_STATUS_REPLY_STATE], STATE_ALARM);
    assert_int_equal(st.v[F_STATUS_REPLY_ALARM], ALARM_PULSE_OVERRUN);
}

static void test_settings_persist_and_corruption_gives_defaults(void **state)
{
    (void)state;
    uint32_t set[2] = {SETTING_BOARD_ID, 4242};
    assert_int_equal(host_call(MSG_SET_SETTING, set).v[F_SETTING_VALUE], 4242);
    struct hmsg r = host_call(MSG_SAVE_SETTINGS, NULL);
    assert_int_equal(r.id, MSG_OK);
    uint8_t saved[FAKE_EEPROM];
    memcpy(saved, fake.eeprom, FAKE_EEPROM);
    /* reboot with the same EEPROM: the value survives */
    host_reset();
    memcpy(fake.eeprom, saved, FAKE_EEPROM);
    controller_init(RESET_CAUSE_WATCHDOG);
    host_pump();
    r = host_call(MSG_IDENTIFY, NULL);
    assert_int_equal(r.v[F_IDENTITY_BOARD_ID], 4242);
    assert_int_equal(r.v[F_IDENTITY_RESET_CAUSE], RESET_CAUSE_WATCHDOG);
    /* one flipped bit: CRC fails, defaults are used */
    host_reset();
    memcpy(fake.eeprom, saved, FAKE_EEPROM);
    fake.eeprom[3] ^= 0x04;
    controller_init(RESET_CAUSE_POWER_ON);
    r = host_call(MSG_IDENTIFY, NULL);
    assert_int_equal(r.v[F_IDENTITY_BOARD_ID], 0);
    /* an EEPROM that does not hold what is written is reported */
    fake.eeprom_fail = 1;
    r = host_call(MSG_SAVE_SETTINGS, NULL);
    assert_int_equal(r.id, MSG_ERROR);
    assert_int_equal(r.v[F_ERROR_CODE], ERROR_EEPROM);
    /* out-of-range values are refused and leave the setting as it was */
    uint32_t bad[2] = {SETTING_HOST_TIMEOUT_MS, 100};
    r = host_call(MSG_SET_SETTING, bad);
    assert_int_equal(r.v[F_ERROR_CODE], ERROR_RANGE);
    uint32_t key[1] = {SETTING_HOST_TIMEOUT_MS};
    assert_int_equal(host_call(MSG_GET_SETTING, key).v[F_SETTING_VALUE], 5000);
}

int main(void)
{
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_vectors_load),
        cmocka_unit_test(test_vectors_crc_and_cobs),
        cmocka_unit_test(test_vectors_frames_decode_and_encode),
        cmocka_unit_test(test_vectors_firmware_replies),
        cmocka_unit_test(test_vectors_stream_resync),
        cmocka_unit_test_setup(test_duplicate_seq_is_answered_not_executed, setup),
        cmocka_unit_test_setup(test_identify_always_runs_and_resets_dedup, setup),
        cmocka_unit_test_setup(test_events_retransmitted_until_acked, setup),
        cmocka_unit_test_setup(test_bad_crc_is_nacked_and_changes_nothing, setup),
        cmocka_unit_test_setup(test_refire_interval_enforced, setup),
        cmocka_unit_test_setup(test_fire_records_go_before_their_elapsed_time_wraps, setup),
        cmocka_unit_test(test_crc_equals_the_bitwise_division),
        cmocka_unit_test_setup(test_duty_budget_enforced, setup),
        cmocka_unit_test_setup(test_pulse_never_longer_than_asked_or_max, setup),
        cmocka_unit_test_setup(test_settings_persist_and_corruption_gives_defaults, setup),
    };
    return cmocka_run_group_tests_name("link", tests, NULL, NULL);
}
