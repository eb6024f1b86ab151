/* Sequencer behaviour through the command interface: sequences, pacing, trigger modes, faults, alarms. */
#include <stdarg.h>
#include <stddef.h>
#include <setjmp.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include <cmocka.h>
#include "controller.h"
#include "fake_port.h"
#include "host_sim.h"
#include "proto_gen.h"
#include "vectors.h"

static void configure(uint16_t id, uint8_t n, uint8_t trigger, uint8_t pacing, const uint8_t *lamps)
{
    uint32_t c[NF_SEQ_CONFIG] = {id, n, trigger, pacing, 0, 50, 200};
    struct hmsg r = host_call(MSG_SEQ_CONFIG, c);
    assert_int_equal(r.id, MSG_OK);
    for (uint8_t i = 0; i < n; i++) {
        uint32_t f[NF_SEQ_FRAME] = {i, lamps[i], 500, 200, 2000};
        r = host_call(MSG_SEQ_FRAME, f);
        assert_int_equal(r.id, MSG_OK);
    }
}

static struct hmsg call1(uint8_t id, uint32_t a)
{
    uint32_t v[1] = {a};
    return host_call(id, v);
}

static struct hmsg call2(uint8_t id, uint32_t a, uint32_t b)
{
    uint32_t v[2] = {a, b};
    return host_call(id, v);
}

static int setup(void **state)
{
    (void)state;
    host_reset();
    fake.cam.enabled = 1;
    return 0;
}

/* Run a host-acked sequence to the end, answering every FRAME with NEXT(advance); returns FRAME events seen. */
static int run_acked(uint8_t n)
{
    int frames = 0;
    for (;;) {
        int i = host_wait_event(MSG_FRAME, 2000000);
        if (i < 0)
            return frames;
        frames++;
        uint8_t k = (uint8_t)host.events[i].v[F_FRAME_FRAME];
        struct hmsg r = call2(MSG_NEXT, k, NEXT_ACTION_ADVANCE);
        assert_int_equal(r.id, MSG_OK);
        if (k + 1 == n)
            return frames;
    }
}

static void test_full_sequence_fires_each_lamp_once_in_order(void **state)
{
    (void)state;
    uint8_t lamps[64];
    for (int i = 0; i < 64; i++)
        lamps[i] = (uint8_t)((i * 37) % 64); /* a permutation, not the identity */
    configure(7, 64, TRIGGER_CONTROLLER, PACING_HOST_ACK, lamps);
    assert_int_equal(call1(MSG_SEQ_START, 7).id, MSG_OK);
    assert_int_equal(run_acked(64), 64);
    assert_int_equal(fake.nfires, 64);
    uint32_t nframe = 0;
    for (uint32_t i = 0; i < host.nevents; i++) {
        struct hmsg *e = &host.events[i];
        if (e->id != MSG_FRAME)
            continue;
        assert_int_equal(e->v[F_FRAME_STATUS], FRAME_STATUS_OK);
        assert_int_equal(e->v[F_FRAME_LAMP], lamps[nframe]);
        assert_int_equal(fake.fires[nframe].lamp, lamps[nframe]);
        /* timestamps are ordered release < xsync <= fire < confirm, and the pulse lasted what was asked */
        assert_true(e->v[F_FRAME_T_RELEASE] < e->v[F_FRAME_T_XSYNC]);
        assert_true(e->v[F_FRAME_T_XSYNC] <= e->v[F_FRAME_T_FIRE]);
        assert_true(e->v[F_FRAME_T_FIRE] < e->v[F_FRAME_T_CONFIRM]);
        assert_int_equal(e->v[F_FRAME_PULSE_US], 500);
        assert_int_equal(fake.fires[nframe].t_off - fake.fires[nframe].t_on, 500);
        nframe++;
    }
    assert_int_equal(nframe, 64);
    int s = host_last_event(MSG_STATE);
    assert_int_equal(host.events[s].v[F_STATE_STATE], STATE_DONE);
    struct hmsg st = host_call(MSG_STATUS, NULL);
    assert_int_equal(st.v[F_STATUS_REPLY_STATE], STATE_DONE);
    assert_int_equal(fake.gate_on, 0);
}

static void test_retransmitted_start_does_not_start_twice(void **state)
{
    (void)state;
    uint8_t lamps[2] = {3, 4};
    configure(9, 2, TRIGGER_CONTROLLER, PACING_HOST_ACK, lamps);
    assert_int_equal(call1(MSG_SEQ_START, 9).id, MSG_OK);
    assert_int_equal(run_acked(2), 2);
    /* Same id again after it finished (a late retransmission with a new seq number): no new run. */
    assert_int_equal(call1(MSG_SEQ_START, 9).id, MSG_OK);
    fake_run(500000, 50);
    host_pump();
    assert_int_equal(fake.nfires, 2);
    assert_int_equal(host_count_events(MSG_FRAME), 2);
}

static void test_no_xsync_reports_and_waits(void **state)
{
    (void)state;
    uint8_t lamps[1] = {5};
    fake.cam.busy = 1;
    configure(1, 1, TRIGGER_CONTROLLER, PACING_HOST_ACK, lamps);
    call1(MSG_SEQ_START, 1);
    int i = host_wait_event(MSG_FRAME, 1000000);
    assert_true(i >= 0);
    assert_int_equal(host.events[i].v[F_FRAME_STATUS], FRAME_STATUS_NO_XSYNC);
    assert_int_equal(host.events[i].v[F_FRAME_T_FIRE], 0);
    assert_int_equal(fake.nfires, 0);
    /* The host can ask for the frame again once the camera is back. */
    fake.cam.busy = 0;
    assert_int_equal(call2(MSG_NEXT, 0, NEXT_ACTION_REPEAT).id, MSG_OK);
    i = host_wait_event(MSG_FRAME, 1000000);
    assert_int_equal(host.events[i].v[F_FRAME_STATUS], FRAME_STATUS_OK);
    assert_int_equal(host.events[i].v[F_FRAME_ATTEMPT], 1);
}

static void test_dead_lamp_reports_no_flash(void **state)
{
    (void)state;
    uint8_t lamps[3] = {11, 12, 13};
    fake.cam.dead_lamp = 12;
    configure(2, 3, TRIGGER_CONTROLLER, PACING_HOST_ACK, lamps);
    call1(MSG_SEQ_START, 2);
    run_acked(3);
    uint32_t k = 0;
    for (uint32_t i = 0; i < host.nevents; i++)
        if (host.events[i].id == MSG_FRAME) {
            uint32_t want = host.events[i].v[F_FRAME_LAMP] == 12 ? FRAME_STATUS_NO_FLASH : FRAME_STATUS_OK;
            assert_int_equal(host.events[i].v[F_FRAME_STATUS], want);
            k++;
        }
    assert_int_equal(k, 3);
}

static void test_double_xsync_fires_once(void **state)
{
    (void)state;
    uint8_t lamps[1] = {20};
    fake.cam.double_xsync = 1;
    configure(3, 1, TRIGGER_CONTROLLER, PACING_HOST_ACK, lamps);
    call1(MSG_SEQ_START, 3);
    int i = host_wait_event(MSG_FRAME, 1000000);
    assert_int_equal(host.events[i].v[F_FRAME_STATUS], FRAME_STATUS_DOUBLE_XSYNC);
    assert_int_equal(host.events[i].v[F_FRAME_XSYNC_COUNT], 2);
    assert_int_equal(fake.nfires, 1);
}

static void test_host_trigger_mode_arms_then_fires_on_xsync(void **state)
{
    (void)state;
    uint8_t lamps[2] = {40, 41};
    fake.cam.enabled = 0; /* the host triggers the camera; the test plays the camera */
    configure(4, 2, TRIGGER_HOST, PACING_HOST_ACK, lamps);
    uint32_t since = host.nevents; /* (the next frame is armed as NEXT is handled, before its answer) */
    call1(MSG_SEQ_START, 4);
    for (uint8_t k = 0; k < 2; k++) {
        int a = host_wait_event_since(MSG_ARMED, since, 100000);
        assert_true(a >= 0);
        assert_int_equal(host.events[a].v[F_ARMED_LAMP], lamps[k]);
        assert_int_equal(fake.shutter, 0); /* never touches the release line in this mode */
        fake_run(5000, 10);
        fake_xsync();
        fake_run(40, 10);
        fake_photodiode();
        int f = host_wait_event(MSG_FRAME, 100000);
        assert_int_equal(host.events[f].v[F_FRAME_STATUS], FRAME_STATUS_OK);
        since = host.nevents;
        call2(MSG_NEXT, k, NEXT_ACTION_ADVANCE);
    }
    assert_int_equal(fake.nfires, 2);
}

static void test_capture_newer_than_now_is_not_an_overrun(void **state)
{
    (void)state;
    uint8_t lamps[1] = {44};
    fake.cam.enabled = 0;
    configure(16, 1, TRIGGER_HOST, PACING_HOST_ACK, lamps);
    call1(MSG_SEQ_START, 16);
    assert_true(host_wait_event(MSG_ARMED, 100000) >= 0);
    fake.xsync_in_read = 1; /* the X-sync interrupt fires between `now` and the snapshot */
    fake_run(100, 10);
    fake_run(40, 10);
    fake_photodiode();
    int f = host_wait_event(MSG_FRAME, 100000);
    assert_true(f >= 0);
    assert_int_equal(host.events[f].v[F_FRAME_STATUS], FRAME_STATUS_OK);
    assert_int_equal(host.events[f].v[F_FRAME_PULSE_US], 500);
    struct hmsg st = host_call(MSG_STATUS, NULL);
    assert_int_equal(st.v[F_STATUS_REPLY_ALARM], ALARM_NONE);
}

static void test_free_run_completes_without_next(void **state)
{
    (void)state;
    uint8_t lamps[4] = {1, 2, 3, 4};
    configure(5, 4, TRIGGER_CONTROLLER, PACING_FREE_RUN, lamps);
    call1(MSG_SEQ_START, 5);
    fake_run(2000000, 50);
    host_pump();
    assert_int_equal(host_count_events(MSG_FRAME), 4);
    assert_int_equal(host.events[host.nevents - 1].id, MSG_STATE);
    assert_int_equal(host.events[host.nevents - 1].v[F_STATE_STATE], STATE_DONE);
    /* interval_ms = 200: releases are 200 ms apart */
    for (uint32_t i = 1; i < fake.nfires; i++)
        assert_true(fake.fires[i].t_on - fake.fires[i - 1].t_on >= 200000);
}

static void test_abort_turns_everything_off(void **state)
{
    (void)state;
    uint8_t lamps[2] = {8, 9};
    fake.cam.shutter_lag_us = 100000;
    configure(6, 2, TRIGGER_CONTROLLER, PACING_HOST_ACK, lamps);
    call1(MSG_SEQ_START, 6);
    fake_run(10000, 10); /* released, waiting for X-sync */
    assert_int_equal(host_call(MSG_ABORT, NULL).id, MSG_OK);
    host_pump();
    assert_int_equal(fake.shutter, 0);
    assert_int_equal(fake.armed, 0);
    fake_run(200000, 50); /* the camera's late X-sync must not light anything */
    assert_int_equal(fake.nfires, 0);
    int f = host_last_event(MSG_FRAME);
    assert_true(f >= 0);
    assert_int_equal(host.events[f].v[F_FRAME_STATUS], FRAME_STATUS_ABORTED);
    assert_int_equal(host_call(MSG_STATUS, NULL).v[F_STATUS_REPLY_STATE], STATE_ABORTED);
}

static void test_interlock_open_refuses_and_aborts(void **state)
{
    (void)state;
    uint8_t lamps[3] = {1, 2, 3};
    configure(10, 3, TRIGGER_CONTROLLER, PACING_HOST_ACK, lamps);
    fake.interlock_closed = 0;
    struct hmsg r = call1(MSG_SEQ_START, 10);
    assert_int_equal(r.id, MSG_ERROR);
    assert_int_equal(r.v[F_ERROR_CODE], ERROR_INTERLOCK_OPEN);
    fake.interlock_closed = 1;
    assert_int_equal(call1(MSG_SEQ_START, 10).id, MSG_OK);
    int f = host_wait_event(MSG_FRAME, 1000000);
    call2(MSG_NEXT, (uint32_t)host.events[f].v[F_FRAME_FRAME], 0);
    fake_run(1000, 10);
    fake.interlock_closed = 0; /* dome opened mid-sequence */
    fake_run(100000, 10);
    host_pump();
    assert_int_equal(fake.nfires, 1);
    assert_int_equal(fake.gate_on, 0);
    struct hmsg st = host_call(MSG_STATUS, NULL);
    assert_int_equal(st.v[F_STATUS_REPLY_STATE], STATE_ALARM);
    assert_int_equal(st.v[F_STATUS_REPLY_ALARM], ALARM_INTERLOCK);
    /* Still open: alarm cannot be cleared; test fire refused. */
    assert_int_equal(host_call(MSG_CLEAR_ALARM, NULL).v[F_ERROR_CODE], ERROR_INTERLOCK_OPEN);
    uint32_t tf[NF_TEST_FIRE] = {5, 500, 1000};
    assert_int_equal(host_call(MSG_TEST_FIRE, tf).v[F_ERROR_CODE], ERROR_ALARM_ACTIVE);
    fake.interlock_closed = 1;
    assert_int_equal(host_call(MSG_CLEAR_ALARM, NULL).id, MSG_OK);
    assert_int_equal(host_call(MSG_STATUS, NULL).v[F_STATUS_REPLY_STATE], STATE_IDLE);
}

static void test_next_with_the_dome_open_releases_nothing(void **state)
{
    (void)state;
    uint8_t lamps[2] = {1, 2};
    configure(12, 2, TRIGGER_CONTROLLER, PACING_HOST_ACK, lamps);
    assert_int_equal(call1(MSG_SEQ_START, 12).id, MSG_OK);
    int f = host_wait_event(MSG_FRAME, 1000000);
    assert_true(f >= 0);
    fake_run(100000, 10);               /* the release is over, and low long enough for the next */
    uint32_t released = fake.t_shutter;
    fake.interlock_closed = 0;          /* opened between two passes of the main loop, just before NEXT */
    uint32_t next[2] = {0, NEXT_ACTION_ADVANCE};
    host_send(MSG_NEXT, next);
    assert_int_equal(fake.shutter, 0);  /* handling NEXT did not release with the dome open */
    fake_run(100000, 10);
    assert_int_equal(fake.t_shutter, released); /* NEXT started no release of its own */
    assert_int_equal(fake.shutter, 0);
    assert_int_equal(fake.nfires, 1);
    struct hmsg st = host_call(MSG_STATUS, NULL);
    assert_int_equal(st.v[F_STATUS_REPLY_STATE], STATE_ALARM);
    assert_int_equal(st.v[F_STATUS_REPLY_ALARM], ALARM_INTERLOCK);
}

static void test_host_silence_aborts_running_sequence(void **state)
{
    (void)state;
    uint8_t lamps[2] = {1, 2};
    configure(11, 2, TRIGGER_CONTROLLER, PACING_HOST_ACK, lamps);
    call1(MSG_SEQ_START, 11);
    host.auto_ack = 0;
    fake_run(4900000, 100); /* default HOST_TIMEOUT_MS = 5000 */
    struct hmsg st = host_call(MSG_STATUS, NULL);
    assert_int_equal(st.v[F_STATUS_REPLY_STATE], STATE_RUNNING);
    fake_run(5100000, 100);
    st = host_call(MSG_STATUS, NULL);
    assert_int_equal(st.v[F_STATUS_REPLY_STATE], STATE_ALARM);
    assert_int_equal(st.v[F_STATUS_REPLY_ALARM], ALARM_HOST_TIMEOUT);
}

static void test_next_is_idempotent_and_checked(void **state)
{
    (void)state;
    uint8_t lamps[3] = {1, 2, 3};
    configure(12, 3, TRIGGER_CONTROLLER, PACING_HOST_ACK, lamps);
    call1(MSG_SEQ_START, 12);
    struct hmsg r = call2(MSG_NEXT, 0, 0); /* frame 0 not reported yet */
    assert_int_equal(r.id, MSG_ERROR);
    assert_int_equal(r.v[F_ERROR_CODE], ERROR_STALE);
    host_wait_event(MSG_FRAME, 1000000);
    assert_int_equal(call2(MSG_NEXT, 0, 0).id, MSG_OK);
    assert_int_equal(call2(MSG_NEXT, 0, 0).id, MSG_OK); /* again, with a new seq: no double advance */
    host_wait_event(MSG_FRAME, 1000000);
    struct hmsg st = host_call(MSG_STATUS, NULL);
    assert_int_equal(st.v[F_STATUS_REPLY_FRAME], 1);
    assert_int_equal(fake.nfires, 2);
}

static void test_config_refused_while_running(void **state)
{
    (void)state;
    uint8_t lamps[1] = {1};
    configure(13, 1, TRIGGER_CONTROLLER, PACING_HOST_ACK, lamps);
    call1(MSG_SEQ_START, 13);
    uint32_t c[NF_SEQ_CONFIG] = {14, 1, 0, 0, 0, 50, 0};
    struct hmsg r = host_call(MSG_SEQ_CONFIG, c);
    assert_int_equal(r.id, MSG_ERROR);
    assert_int_equal(r.v[F_ERROR_CODE], ERROR_BAD_STATE);
    /* SEQ_START of an id that was never configured */
    host_call(MSG_ABORT, NULL);
    r = call1(MSG_SEQ_START, 99);
    assert_int_equal(r.v[F_ERROR_CODE], ERROR_NOT_LOADED);
}

static void test_incomplete_load_refuses_start(void **state)
{
    (void)state;
    uint32_t c[NF_SEQ_CONFIG] = {15, 3, 0, 0, 0, 50, 0};
    host_call(MSG_SEQ_CONFIG, c);
    uint32_t f[NF_SEQ_FRAME] = {0, 1, 500, 200, 2000};
    host_call(MSG_SEQ_FRAME, f);
    struct hmsg r = call1(MSG_SEQ_START, 15);
    assert_int_equal(r.v[F_ERROR_CODE], ERROR_NOT_LOADED);
    uint32_t f3[NF_SEQ_FRAME] = {3, 1, 500, 200, 2000}; /* index beyond frame_count */
    r = host_call(MSG_SEQ_FRAME, f3);
    assert_int_equal(r.v[F_ERROR_CODE], ERROR_RANGE);
    assert_int_equal(r.v[F_ERROR_FIELD], F_SEQ_FRAME_INDEX);
    r = call1(MSG_GET_FRAME, 0);
    assert_int_equal(r.id, MSG_FRAME_INFO);
    assert_int_equal(r.v[F_FRAME_INFO_LAMP], 1);
    assert_int_equal(call1(MSG_GET_FRAME, 1).v[F_ERROR_CODE], ERROR_NOT_LOADED);
}

/* The digest of the sequence in vector seq_digest_example (loaded here through the commands) is the CRC the Python
 * side computed from the same sequence; a frame changed afterwards changes it; a partial load has none. */
static void test_sequence_digest_matches_the_shared_vector(void **state)
{
    (void)state;
    static struct vec vs[128];
    int n = vectors_load(vs, 128), want = -1;
    for (int i = 0; i < n; i++)
        if (!strcmp(vs[i].name, "seq_digest_example"))
            want = vs[i].crc;
    assert_true(want >= 0);
    assert_int_equal(host_call(MSG_GET_SEQ_DIGEST, NULL).v[F_ERROR_CODE], ERROR_NOT_LOADED);
    uint32_t c[NF_SEQ_CONFIG] = {513, 2, TRIGGER_CONTROLLER, PACING_HOST_ACK, 0, 20, 0};
    assert_int_equal(host_call(MSG_SEQ_CONFIG, c).id, MSG_OK);
    uint32_t f0[NF_SEQ_FRAME] = {0, 37, 500, 2000, 5000}, f1[NF_SEQ_FRAME] = {1, 0, 10, 30000, 50};
    assert_int_equal(host_call(MSG_SEQ_FRAME, f0).id, MSG_OK);
    assert_int_equal(host_call(MSG_GET_SEQ_DIGEST, NULL).v[F_ERROR_CODE], ERROR_NOT_LOADED);
    assert_int_equal(host_call(MSG_SEQ_FRAME, f1).id, MSG_OK);
    struct hmsg r = host_call(MSG_GET_SEQ_DIGEST, NULL);
    assert_int_equal(r.id, MSG_SEQ_DIGEST);
    assert_int_equal(r.v[F_SEQ_DIGEST_SEQ_ID], 513);
    assert_int_equal(r.v[F_SEQ_DIGEST_FRAME_COUNT], 2);
    assert_int_equal(r.v[F_SEQ_DIGEST_CRC], want);
    f1[1] = 1;
    assert_int_equal(host_call(MSG_SEQ_FRAME, f1).id, MSG_OK);
    assert_int_not_equal(host_call(MSG_GET_SEQ_DIGEST, NULL).v[F_SEQ_DIGEST_CRC], want);
}

/* SEQ_LAMPS loads in one command what SEQ_FRAME loads frame by frame (the digests agree), refuses a run past
 * frame_count without writing any of it, and the sequence it loads fires its lamps in order. */
static void test_seq_lamps_loads_what_seq_frame_loads(void **state)
{
    (void)state;
    enum { N = 45 };
    uint8_t lamps[N];
    for (int i = 0; i < N; i++)
        lamps[i] = (uint8_t)((i * 29 + 5) % 64);
    configure(600, N, TRIGGER_CONTROLLER, PACING_HOST_ACK, lamps);
    struct hmsg r = host_call(MSG_GET_SEQ_DIGEST, NULL);
    assert_int_equal(r.id, MSG_SEQ_DIGEST);
    uint32_t want = r.v[F_SEQ_DIGEST_CRC];

    uint32_t c[NF_SEQ_CONFIG] = {600, N, TRIGGER_CONTROLLER, PACING_HOST_ACK, 0, 50, 200};
    assert_int_equal(host_call(MSG_SEQ_CONFIG, c).id, MSG_OK);
    uint32_t m[NF_SEQ_LAMPS] = {0};
    m[F_SEQ_LAMPS_PULSE_US] = 500, m[F_SEQ_LAMPS_XSYNC_TIMEOUT_MS] = 200, m[F_SEQ_LAMPS_CONFIRM_US] = 2000;
    m[F_SEQ_LAMPS_INDEX] = 40, m[F_SEQ_LAMPS_COUNT] = 6; /* frames 40..45: one past the end */
    for (int k = 0; k < 6; k++)
        m[F_SEQ_LAMPS_LAMP_0 + k] = 9;
    r = host_call(MSG_SEQ_LAMPS, m);
    assert_int_equal(r.v[F_ERROR_CODE], ERROR_RANGE);
    assert_int_equal(r.v[F_ERROR_FIELD], F_SEQ_LAMPS_COUNT);
    assert_int_equal(r.v[F_ERROR_DETAIL], N);
    assert_int_equal(call1(MSG_GET_FRAME, 40).v[F_ERROR_CODE], ERROR_NOT_LOADED);
    for (int first = 0; first < N; first += R_SEQ_LAMPS_LAMP) {
        int count = N - first < R_SEQ_LAMPS_LAMP ? N - first : R_SEQ_LAMPS_LAMP;
        m[F_SEQ_LAMPS_INDEX] = (uint32_t)first, m[F_SEQ_LAMPS_COUNT] = (uint32_t)count;
        for (int k = 0; k < R_SEQ_LAMPS_LAMP; k++)
            m[F_SEQ_LAMPS_LAMP_0 + k] = k < count ? lamps[first + k] : 0;
        assert_int_equal(call1(MSG_SEQ_START, 600).v[F_ERROR_CODE], ERROR_NOT_LOADED); /* not all loaded yet */
        assert_int_equal(host_call(MSG_SEQ_LAMPS, m).id, MSG_OK);
    }
    r = host_call(MSG_GET_SEQ_DIGEST, NULL);
    assert_int_equal(r.id, MSG_SEQ_DIGEST);
    assert_int_equal(r.v[F_SEQ_DIGEST_CRC], want);
    r = call1(MSG_GET_FRAME, 41);
    assert_int_equal(r.v[F_FRAME_INFO_LAMP], lamps[41]);
    assert_int_equal(r.v[F_FRAME_INFO_CONFIRM_US], 2000);
    assert_int_equal(call1(MSG_SEQ_START, 600).id, MSG_OK);
    assert_int_equal(run_acked(N), N);
    assert_int_equal(fake.nfires, N);
    for (int i = 0; i < N; i++)
        assert_int_equal(fake.fires[i].lamp, lamps[i]);
}

/* A reset forgets when each lamp last fired: a lamp that fired just before a brown-out is not fired again within
 * the re-fire floor, whether a test fire asks (refused, with the time to wait) or a sequence reloaded at once. */
static void test_no_lamp_fires_within_the_floor_of_a_reset(void **state)
{
    (void)state;
    uint32_t tf[NF_TEST_FIRE] = {5, 500, 1000};
    assert_int_equal(host_call(MSG_TEST_FIRE, tf).id, MSG_OK);
    fake_run(20000, 100);
    assert_int_equal(fake.nfires, 1);
    uint32_t t_boot = fake.now;
    controller_init(RESET_CAUSE_BROWN_OUT); /* RAM lost: lamp 5's fire is forgotten */
    host_pump();
    struct hmsg r = host_call(MSG_TEST_FIRE, tf);
    assert_int_equal(r.v[F_ERROR_CODE], ERROR_SAFETY_REFIRE);
    assert_true(r.v[F_ERROR_DETAIL] > 90 && r.v[F_ERROR_DETAIL] <= PROTO_MIN_REFIRE_FLOOR_MS);
    uint8_t lamps[1] = {5};
    configure(40, 1, TRIGGER_CONTROLLER, PACING_HOST_ACK, lamps);
    assert_int_equal(call1(MSG_SEQ_START, 40).id, MSG_OK);
    assert_int_equal(run_acked(1), 1);
    assert_int_equal(fake.nfires, 2);
    assert_true(fake.fires[1].t_on - t_boot >= PROTO_MIN_REFIRE_FLOOR_MS * 1000UL);
}

/* Ambient frames: released and exposed as any frame, the gate opened on an empty chain (no lamp lit), reported with
 * lamp PROTO_NO_LAMP and no pulse; FRAME_INFO says the same. */
static void test_ambient_frames_fire_no_lamp(void **state)
{
    (void)state;
    uint32_t c[NF_SEQ_CONFIG] = {41, 3, TRIGGER_CONTROLLER, PACING_HOST_ACK, 0, 50, 200};
    assert_int_equal(host_call(MSG_SEQ_CONFIG, c).id, MSG_OK);
    uint32_t a0[NF_SEQ_AMBIENT] = {0, 200, 2000}, a2[NF_SEQ_AMBIENT] = {2, 200, 2000};
    uint32_t f1[NF_SEQ_FRAME] = {1, 9, 500, 200, 2000};
    assert_int_equal(host_call(MSG_SEQ_AMBIENT, a0).id, MSG_OK);
    assert_int_equal(host_call(MSG_SEQ_FRAME, f1).id, MSG_OK);
    assert_int_equal(host_call(MSG_SEQ_AMBIENT, a2).id, MSG_OK);
    struct hmsg info = call1(MSG_GET_FRAME, 2);
    assert_int_equal(info.id, MSG_FRAME_INFO);
    assert_int_equal(info.v[F_FRAME_INFO_LAMP], PROTO_NO_LAMP);
    assert_int_equal(info.v[F_FRAME_INFO_PULSE_US], 0);
    uint32_t past[NF_SEQ_AMBIENT] = {3, 200, 2000};
    assert_int_equal(host_call(MSG_SEQ_AMBIENT, past).v[F_ERROR_CODE], ERROR_RANGE);   /* beyond frame_count */
    assert_int_equal(call1(MSG_SEQ_START, 41).id, MSG_OK);
    assert_int_equal(run_acked(3), 3);
    uint32_t want_lamp[3] = {PROTO_NO_LAMP, 9, PROTO_NO_LAMP}, k = 0;
    for (uint32_t i = 0; i < host.nevents; i++) {
        struct hmsg *e = &host.events[i];
        if (e->id != MSG_FRAME)
            continue;
        assert_int_equal(e->v[F_FRAME_STATUS], FRAME_STATUS_OK);
        assert_int_equal(e->v[F_FRAME_LAMP], want_lamp[k]);
        assert_true(e->v[F_FRAME_T_XSYNC] != 0);
        if (want_lamp[k] == PROTO_NO_LAMP)
            assert_int_equal(e->v[F_FRAME_PULSE_US], 0);
        k++;
    }
    assert_int_equal(k, 3);
    uint32_t lit = 0;
    for (uint32_t i = 0; i < fake.nfires; i++)
        if (fake.fires[i].lamp != 255) {
            assert_int_equal(fake.fires[i].lamp, 9);
            lit++;
        }
    assert_int_equal(lit, 1);
}

/* A flash seen in an ambient frame's dark window is reported, not taken for the room's light. */
static void test_ambient_frame_with_a_flash_is_a_stray_flash(void **state)
{
    (void)state;
    uint32_t c[NF_SEQ_CONFIG] = {42, 1, TRIGGER_CONTROLLER, PACING_HOST_ACK, 0, 50, 200};
    assert_int_equal(host_call(MSG_SEQ_CONFIG, c).id, MSG_OK);
    uint32_t a0[NF_SEQ_AMBIENT] = {0, 200, 2000};
    assert_int_equal(host_call(MSG_SEQ_AMBIENT, a0).id, MSG_OK);
    assert_int_equal(call1(MSG_SEQ_START, 42).id, MSG_OK);
    for (int i = 0; i < 100000 && !fake.cap.fired; i++)
        fake_run(10, 10);
    assert_true(fake.cap.fired);
    fake_photodiode();
    int i = host_wait_event(MSG_FRAME, 1000000);
    assert_true(i >= 0);
    assert_int_equal(host.events[i].v[F_FRAME_LAMP], PROTO_NO_LAMP);
    assert_int_equal(host.events[i].v[F_FRAME_STATUS], FRAME_STATUS_STRAY_FLASH);
}

int main(void)
{
    const struct CMUnitTest tests[] = {
        cmocka_unit_test_setup(test_full_sequence_fires_each_lamp_once_in_order, setup),
        cmocka_unit_test_setup(test_retransmitted_start_does_not_start_twice, setup),
        cmocka_unit_test_setup(test_no_xsync_reports_and_waits, setup),
        cmocka_unit_test_setup(test_dead_lamp_reports_no_flash, setup),
        cmocka_unit_test_setup(test_double_xsync_fires_once, setup),
        cmocka_unit_test_setup(test_host_trigger_mode_arms_then_fires_on_xsync, setup),
        cmocka_unit_test_setup(test_capture_newer_than_now_is_not_an_overrun, setup),
        cmocka_unit_test_setup(test_free_run_completes_without_next, setup),
        cmocka_unit_test_setup(test_abort_turns_everything_off, setup),
        cmocka_unit_test_setup(test_interlock_open_refuses_and_aborts, setup),
        cmocka_unit_test_setup(test_next_with_the_dome_open_releases_nothing, setup),
        cmocka_unit_test_setup(test_host_silence_aborts_running_sequence, setup),
        cmocka_unit_test_setup(test_next_is_idempotent_and_checked, setup),
        cmocka_unit_test_setup(test_config_refused_while_running, setup),
        cmocka_unit_test_setup(test_incomplete_load_refuses_start, setup),
        cmocka_unit_test_setup(test_sequence_digest_matches_the_shared_vector, setup),
        cmocka_unit_test_setup(test_seq_lamps_loads_what_seq_frame_loads, setup),
        cmocka_unit_test_setup(test_no_lamp_fires_within_the_floor_of_a_reset, setup),
        cmocka_unit_test_setup(test_ambient_frames_fire_no_lamp, setup),
        cmocka_unit_test_setup(test_ambient_frame_with_a_flash_is_a_stray_flash, setup),
    };
    return cmocka_run_group_tests_name("sequencer", tests, NULL, NULL);
}
