/* The modelling light through the command interface: levels, refusals, and every rule that turns it off. */
#include <stdarg.h>
#include <stddef.h>
#include <setjmp.h>
#include <stdint.h>
#include <cmocka.h>
#include "controller.h"
#include "fake_port.h"
#include "host_sim.h"
#include "proto_gen.h"

static struct hmsg light(uint32_t level)
{
    uint32_t v[NF_MODLIGHT] = {level};
    return host_call(MSG_MODLIGHT, v);
}

static struct hmsg set_setting(uint32_t key, uint32_t value)
{
    uint32_t v[NF_SET_SETTING] = {key, value};
    return host_call(MSG_SET_SETTING, v);
}

/* The cause of the newest MODLIGHT_OFF event, or -1 when none came. */
static int last_off_cause(void)
{
    host_pump();
    int i = host_last_event(MSG_MODLIGHT_OFF);
    return i < 0 ? -1 : (int)host.events[i].v[F_MODLIGHT_OFF_CAUSE];
}

static int setup(void **state)
{
    (void)state;
    host_reset();
    fake.cam.enabled = 1;
    return 0;
}

static void test_level_is_set_read_back_and_turned_off(void **state)
{
    (void)state;
    assert_int_equal(fake.modlight, 0); /* off from boot */
    struct hmsg r = light(40);
    assert_int_equal(r.id, MSG_MODLIGHT_STATE);
    assert_int_equal(r.v[F_MODLIGHT_STATE_LEVEL], 40);
    assert_int_equal(r.v[F_MODLIGHT_STATE_REMAINING_S], 300); /* the default timeout */
    assert_int_equal(r.v[F_MODLIGHT_STATE_CAUSE], MODLIGHT_CAUSE_HOST);
    assert_int_equal(fake.modlight, 40);
    fake_run(2000000, 1000);
    r = host_call(MSG_GET_MODLIGHT, NULL);
    assert_int_equal(r.v[F_MODLIGHT_STATE_LEVEL], 40);
    assert_int_equal(r.v[F_MODLIGHT_STATE_REMAINING_S], 298);
    assert_int_equal(light(0).v[F_MODLIGHT_STATE_LEVEL], 0);
    assert_int_equal(fake.modlight, 0);
    assert_int_equal(last_off_cause(), -1); /* the host's own off is no news to it */
}

static void test_level_over_100_is_refused_and_changes_nothing(void **state)
{
    (void)state;
    light(30);
    struct hmsg r = light(101);
    assert_int_equal(r.id, MSG_ERROR);
    assert_int_equal(r.v[F_ERROR_CODE], ERROR_RANGE);
    assert_int_equal(r.v[F_ERROR_FIELD], F_MODLIGHT_LEVEL);
    assert_int_equal(fake.modlight, 30);
}

static void test_times_out_by_itself(void **state)
{
    (void)state;
    assert_int_equal(set_setting(SETTING_MODLIGHT_TIMEOUT_S, 10).id, MSG_SETTING);
    light(100);
    fake_run(9900000, 1000);
    assert_int_equal(fake.modlight, 100);
    fake_run(200000, 1000);
    assert_int_equal(fake.modlight, 0);
    assert_int_equal(last_off_cause(), MODLIGHT_CAUSE_TIMEOUT);
    struct hmsg r = host_call(MSG_GET_MODLIGHT, NULL);
    assert_int_equal(r.v[F_MODLIGHT_STATE_LEVEL], 0);
    assert_int_equal(r.v[F_MODLIGHT_STATE_CAUSE], MODLIGHT_CAUSE_TIMEOUT);
    assert_int_equal(set_setting(SETTING_MODLIGHT_TIMEOUT_S, 5).v[F_ERROR_CODE], ERROR_RANGE); /* floor 10 s */
}

static void test_a_sequence_turns_it_off_before_its_first_exposure_and_refuses_it(void **state)
{
    (void)state;
    uint32_t c[NF_SEQ_CONFIG] = {3, 2, TRIGGER_CONTROLLER, PACING_HOST_ACK, 0, 50, 200};
    assert_int_equal(host_call(MSG_SEQ_CONFIG, c).id, MSG_OK);
    for (uint32_t i = 0; i < 2; i++) {
        uint32_t f[NF_SEQ_FRAME] = {i, 10 + i, 500, 200, 2000};
        assert_int_equal(host_call(MSG_SEQ_FRAME, f).id, MSG_OK);
    }
    light(70);
    uint32_t start[1] = {3};
    assert_int_equal(host_call(MSG_SEQ_START, start).id, MSG_OK);
    assert_int_equal(fake.modlight, 0);
    assert_int_equal(last_off_cause(), MODLIGHT_CAUSE_SEQUENCE);
    int f = host_wait_event(MSG_FRAME, 1000000);
    assert_true(f >= 0);
    struct hmsg r = light(50);                      /* refused mid-sequence */
    assert_int_equal(r.id, MSG_ERROR);
    assert_int_equal(r.v[F_ERROR_CODE], ERROR_BAD_STATE);
    assert_int_equal(r.v[F_ERROR_DETAIL], STATE_RUNNING);
    assert_int_equal(fake.modlight, 0);
    uint32_t next[2] = {0, NEXT_ACTION_ADVANCE};
    host_call(MSG_NEXT, next);
    assert_true(host_wait_event_since(MSG_FRAME, (uint32_t)f + 1, 1000000) >= 0);
    next[0] = 1;
    host_call(MSG_NEXT, next);
    fake_run(10000, 10);
    assert_int_equal(fake.nfires, 2);
    assert_int_equal(fake.modlight_exposed, 0);     /* never on with the shutter open or a lamp lit */
    assert_int_equal(light(50).id, MSG_MODLIGHT_STATE); /* allowed again when the sequence is done */
}

static void test_test_fire_turns_it_off(void **state)
{
    (void)state;
    fake_run(200000, 100); /* past the boot's re-fire floor */
    light(60);
    uint32_t tf[NF_TEST_FIRE] = {5, 500, 1000};
    assert_int_equal(host_call(MSG_TEST_FIRE, tf).id, MSG_OK);
    assert_int_equal(fake.modlight, 0);
    assert_int_equal(last_off_cause(), MODLIGHT_CAUSE_TEST_FIRE);
    fake_run(5000, 10);
    assert_int_equal(fake.nfires, 1);
    assert_int_equal(fake.modlight_exposed, 0);
}

static void test_interlock_turns_it_off_and_refuses_it_unless_configured_otherwise(void **state)
{
    (void)state;
    light(80);
    fake.interlock_closed = 0;
    fake_run(1000, 100);
    assert_int_equal(fake.modlight, 0);
    assert_int_equal(last_off_cause(), MODLIGHT_CAUSE_INTERLOCK);
    struct hmsg r = light(80);
    assert_int_equal(r.v[F_ERROR_CODE], ERROR_INTERLOCK_OPEN);
    assert_int_equal(set_setting(SETTING_MODLIGHT_INTERLOCK, 0).id, MSG_SETTING);
    assert_int_equal(light(80).v[F_MODLIGHT_STATE_LEVEL], 80); /* framing with the dome open, if the lab says so */
    fake_run(1000, 100);
    assert_int_equal(fake.modlight, 80);
}

static void test_alarm_turns_it_off_and_refuses_it(void **state)
{
    (void)state;
    uint32_t c[NF_SEQ_CONFIG] = {4, 1, TRIGGER_CONTROLLER, PACING_HOST_ACK, 0, 50, 200};
    host_call(MSG_SEQ_CONFIG, c);
    uint32_t f[NF_SEQ_FRAME] = {0, 3, 500, 200, 2000};
    host_call(MSG_SEQ_FRAME, f);
    uint32_t start[1] = {4};
    host_call(MSG_SEQ_START, start);
    fake.interlock_closed = 0; /* alarm INTERLOCK */
    fake_run(10000, 10);
    fake.interlock_closed = 1;
    assert_int_equal(host_call(MSG_STATUS, NULL).v[F_STATUS_REPLY_STATE], STATE_ALARM);
    assert_int_equal(light(20).v[F_ERROR_CODE], ERROR_ALARM_ACTIVE);
    assert_int_equal(fake.modlight, 0);
    assert_int_equal(host_call(MSG_CLEAR_ALARM, NULL).id, MSG_OK);
    assert_int_equal(light(20).v[F_MODLIGHT_STATE_LEVEL], 20);
}

int main(void)
{
    const struct CMUnitTest tests[] = {
        cmocka_unit_test_setup(test_level_is_set_read_back_and_turned_off, setup),
        cmocka_unit_test_setup(test_level_over_100_is_refused_and_changes_nothing, setup),
        cmocka_unit_test_setup(test_times_out_by_itself, setup),
        cmocka_unit_test_setup(test_a_sequence_turns_it_off_before_its_first_exposure_and_refuses_it, setup),
        cmocka_unit_test_setup(test_test_fire_turns_it_off, setup),
        cmocka_unit_test_setup(test_interlock_turns_it_off_and_refuses_it_unless_configured_otherwise, setup),
        cmocka_unit_test_setup(test_alarm_turns_it_off_and_refuses_it, setup),
    };
    return cmocka_run_group_tests_name("modlight", tests, NULL, NULL);
}
