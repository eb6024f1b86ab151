/* Controller-to-host events: numbered, kept until the host acknowledges them, retransmitted meanwhile. */
#ifndef EVENTS_H
#define EVENTS_H

#include <stdint.h>

#define EVENTS_QUEUE 8

void events_init(uint32_t now_us);
uint8_t events_free(void);
uint8_t events_pending(void);
/* Seq of the oldest unacknowledged event, or of the next one when none is pending. */
uint8_t events_oldest_seq(void);
/* Queue and send an event built from values[] (the message's fields in table order); 0 if the queue was full. */
uint8_t events_push(uint8_t msg_id, const uint32_t *values, uint32_t now_us);
/* Cumulative acknowledgement: drop every pending event up to and including seq. */
void events_ack(uint8_t seq);
/* Retransmit all pending events when the oldest has waited EVENT_RETRY_MS. */
void events_poll(uint32_t now_us);

#endif
