/* Event queue. Events are stored encoded, so a retransmission is byte-identical to the first send. */
#include "events.h"
#include "elapsed.h"
#include "frame.h"
#include "port.h"
#include "proto.h"
#include "settings.h"

static struct {
    uint8_t len;
    uint8_t wire[FRAME_WIRE_MAX];
} queue[EVENTS_QUEUE];
static uint8_t head, count, next_seq;
static uint32_t t_sent;

void events_init(uint32_t now_us)
{
    head = count = next_seq = 0;
    t_sent = now_us;
}

uint8_t events_free(void) { return EVENTS_QUEUE - count; }
uint8_t events_pending(void) { return count; }
uint8_t events_oldest_seq(void) { return (uint8_t)(next_seq - count); }

uint8_t events_push(uint8_t msg_id, const uint32_t *values, uint32_t now_us)
{
    int8_t idx = proto_find(msg_id);
    if (count >= EVENTS_QUEUE || idx < 0)
        return 0;
    uint8_t payload[PROTO_MAX_PAYLOAD];
    uint8_t n = proto_pack(idx, values, payload);
    uint8_t slot = (uint8_t)((head + count) % EVENTS_QUEUE);
    queue[slot].len = frame_encode(next_seq++, msg_id, payload, n, queue[slot].wire);
    count++;
    port_serial_write(queue[slot].wire, queue[slot].len);
    if (count == 1)
        t_sent = now_us;
    return 1;
}

void events_ack(uint8_t seq)
{
    uint8_t covered = (uint8_t)(seq - events_oldest_seq()) + 1; /* how many pending events seq acknowledges */
    if (covered > count)
        return; /* a stale or future ack (e.g. from before a reset): ignore it */
    head = (uint8_t)((head + covered) % EVENTS_QUEUE);
    count -= covered;
}

void events_poll(uint32_t now_us)
{
    if (count == 0 || elapsed_us(now_us, t_sent) < settings_get(SETTING_EVENT_RETRY_MS) * 1000UL)
        return;
    for (uint8_t i = 0; i < count; i++) {
        uint8_t slot = (uint8_t)((head + i) % EVENTS_QUEUE);
        port_serial_write(queue[slot].wire, queue[slot].len);
    }
    t_sent = now_us;
}
