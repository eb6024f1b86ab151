/* Test host: the same framing and table code as the firmware, used from the other end of the link. */
#include <string.h>
#include "host_sim.h"
#include "controller.h"
#include "fake_port.h"
#include "frame.h"
#include "proto.h"

struct host_sim host;

static int decode_next(struct hmsg *m)
{
    static struct frame_rx rx;
    while (host.out_pos < fake.out_len) {
        enum frame_result r = frame_rx_byte(&rx, fake.out[host.out_pos++]);
        if (r == FRAME_BAD || r == FRAME_BAD_CRC) {
            host.bad_frames++;
            continue;
        }
        if (r != FRAME_READY)
            continue;
        uint8_t bad;
        int8_t idx = proto_find(rx.frame[1]);
        m->seq = rx.frame[0];
        m->id = rx.frame[1];
        m->len = (uint8_t)(rx.frame_len - FRAME_MIN);
        memset(m->v, 0, sizeof(m->v));
        if (idx >= 0)
            proto_unpack(idx, rx.frame + FRAME_HEADER, m->len, m->v, &bad);
        return 1;
    }
    return 0;
}

static void send(uint8_t seq, uint8_t id, const uint32_t *v)
{
    uint8_t payload[PROTO_MAX_PAYLOAD], wire[FRAME_WIRE_MAX];
    int8_t idx = proto_find(id);
    uint8_t n = idx >= 0 ? proto_pack(idx, v, payload) : 0;
    uint8_t len = frame_encode(seq, id, payload, n, wire);
    fake_rx(wire, len);
}

static struct hmsg pending_reply;
static int have_pending_reply;

static void absorb(const struct hmsg *m, int *acks_needed)
{
    if (m->id >= 0x80) {
        if (m->seq == host.next_event_seq) {
            if (host.nevents < HOST_EVENTS_MAX)
                host.events[host.nevents++] = *m;
            host.next_event_seq++;
            *acks_needed = 1;
        } else {
            host.repeats++;
            *acks_needed = 1; /* a retransmission: ack again */
        }
    } else {
        pending_reply = *m;
        have_pending_reply = 1;
    }
}

void host_pump(void)
{
    struct hmsg m;
    int acks = 0;
    while (decode_next(&m))
        absorb(&m, &acks);
    if (acks && host.auto_ack) {
        uint32_t v[1] = {(uint8_t)(host.next_event_seq - 1)};
        send(++host.seq, MSG_EVENT_ACK, v);
        while (decode_next(&m)) {
            int dummy;
            absorb(&m, &dummy);
        }
        have_pending_reply = 0; /* the ack's own OK */
    }
}

struct hmsg host_call(uint8_t id, const uint32_t *v)
{
    struct hmsg m;
    int acks = 0;
    host_pump();
    have_pending_reply = 0;
    send(++host.seq, id, v);
    while (decode_next(&m))
        absorb(&m, &acks);
    struct hmsg reply = pending_reply;
    if (!have_pending_reply)
        memset(&reply, 0xEE, sizeof(reply));
    have_pending_reply = 0;
    host_pump();
    return reply;
}

void host_send(uint8_t id, const uint32_t *v)
{
    send(++host.seq, id, v);
}

int host_raw(const uint8_t *wire, uint32_t len, struct hmsg *replies, int max)
{
    struct hmsg m;
    int n = 0, acks = 0;
    host_pump();
    fake_rx(wire, len);
    while (decode_next(&m)) {
        if (m.id >= 0x80)
            absorb(&m, &acks);
        else if (n < max)
            replies[n++] = m;
    }
    return n;
}

void host_reset(void)
{
    fake_reset();
    memset(&host, 0, sizeof(host));
    host.auto_ack = 1;
    controller_init(RESET_CAUSE_POWER_ON);
    host_pump();
    /* A host connects after the boot hold-off (no lamp fires within the re-fire floor of a reset): tests begin
     * there, as a host's handshake does; test_sequencer.c tests the hold-off itself. */
    fake_run(PROTO_MIN_REFIRE_FLOOR_MS * 1000UL, 1000);
    host_pump();
}

int host_wait_event(uint8_t id, uint32_t timeout_us)
{
    return host_wait_event_since(id, host.nevents, timeout_us);
}

int host_wait_event_since(uint8_t id, uint32_t start, uint32_t timeout_us)
{
    uint32_t waited = 0;
    for (;;) {
        host_pump();
        for (uint32_t i = start; i < host.nevents; i++)
            if (host.events[i].id == id)
                return (int)i;
        if (waited >= timeout_us)
            return -1;
        fake_run(100, 10);
        waited += 100;
    }
}

uint32_t host_count_events(uint8_t id)
{
    uint32_t n = 0;
    for (uint32_t i = 0; i < host.nevents; i++)
        n += host.events[i].id == id;
    return n;
}

int host_last_event(uint8_t id)
{
    host_pump();
    for (uint32_t i = host.nevents; i-- > 0;)
        if (host.events[i].id == id)
            return (int)i;
    return -1;
}
