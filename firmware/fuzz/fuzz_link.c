/* libFuzzer target: arbitrary bytes and well-formed commands into the link layer, dispatcher and sequencer,
 * with time, camera and interlock driven by the input; safety invariants are checked after every step. */
#include <stddef.h>
#include <stdint.h>
#include <string.h>
#include "controller.h"
#include "fake_port.h"
#include "frame.h"
#include "proto.h"

static const uint8_t *in;
static size_t left;

static uint8_t take(void)
{
    if (!left)
        return 0;
    left--;
    return *in++;
}

static void check_invariants(void)
{
    for (uint32_t i = 0; i < fake.nfires; i++) {
        if (fake.fires[i].t_off - fake.fires[i].t_on > PROTO_MAX_PULSE_US + 600)
            __builtin_trap(); /* an output longer than the compiled-in maximum */
        if (fake.fires[i].lamp >= PROTO_LAMP_COUNT)
            __builtin_trap(); /* the gate opened with no lamp selected */
    }
    if (fake.gate_on && !fake.interlock_closed)
        __builtin_trap(); /* lit with the dome open after a main-loop pass */
}

static void send_command(void)
{
    static const uint8_t commands[] = {
        MSG_IDENTIFY, MSG_STATUS, MSG_SEQ_CONFIG, MSG_SEQ_FRAME, MSG_SEQ_START, MSG_NEXT, MSG_ABORT,
        MSG_TEST_FIRE, MSG_ALL_OFF, MSG_GET_SETTING, MSG_SET_SETTING, MSG_SAVE_SETTINGS, MSG_DEFAULT_SETTINGS,
        MSG_EVENT_ACK, MSG_CLEAR_ALARM, MSG_GET_FRAME, MSG_SEQ_LAMPS, MSG_GET_SEQ_DIGEST};
    uint8_t id = commands[take() % sizeof(commands)];
    int8_t idx = proto_find(id);
    uint8_t len = proto_length(idx), payload[PROTO_MAX_PAYLOAD], wire[FRAME_WIRE_MAX];
    uint8_t tweak = take();
    if (tweak & 0x80)
        len = (uint8_t)(tweak % (PROTO_MAX_PAYLOAD + 1)); /* sometimes the wrong length */
    for (uint8_t i = 0; i < len; i++)
        payload[i] = take();
    uint8_t n = frame_encode(take(), id, payload, len, wire);
    fake_rx(wire, n);
}

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size)
{
    in = data;
    left = size;
    fake_reset();
    fake.cam.enabled = 1;
    fake.cam.shutter_lag_us = 2000;
    controller_init(RESET_CAUSE_POWER_ON);
    while (left) {
        uint8_t op = take();
        switch (op & 7) {
        case 0: case 1: case 2:
            send_command();
            break;
        case 3:
            fake_run(((uint32_t)take() + 1) * 500, 50);
            break;
        case 4:
            fake.interlock_closed = !fake.interlock_closed;
            controller_poll(); /* the main loop passes every few microseconds */
            break;
        case 5:
            fake_xsync();
            break;
        case 6:
            fake_photodiode();
            break;
        default:
            for (uint8_t n = take() % 32; n && left; n--)
                controller_rx(take()); /* raw bytes: garbage, partial frames, delimiters */
            break;
        }
        check_invariants();
    }
    fake_run(20000, 50);
    check_invariants();
    return 0;
}
