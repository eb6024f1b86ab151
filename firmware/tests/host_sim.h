/* A minimal host for the native tests: sends commands, decodes replies and events, acknowledges events. */
#ifndef HOST_SIM_H
#define HOST_SIM_H

#include <stdint.h>
#include "proto_gen.h"

#define HOST_EVENTS_MAX 1024

struct hmsg {
    uint8_t seq, id, len;
    uint32_t v[PROTO_MAX_FIELDS];
};

struct host_sim {
    uint8_t seq;
    uint32_t out_pos;                 /* how far fake.out has been read */
    struct hmsg events[HOST_EVENTS_MAX];
    uint32_t nevents;
    uint8_t next_event_seq;
    uint8_t auto_ack;
    uint32_t bad_frames;
    uint32_t repeats;                 /* retransmitted events recognised as such */
};

extern struct host_sim host;

void host_reset(void);   /* fake_reset() + controller_init() + read the BOOT event */
/* Send command id with its fields (NF_<id> values) and return the reply to it. */
struct hmsg host_call(uint8_t id, const uint32_t *v);
/* Send raw wire bytes; returns the number of reply frames decoded into replies[]. */
int host_raw(const uint8_t *wire, uint32_t len, struct hmsg *replies, int max);
/* Read controller output: log new events (in order, once each) and ack them when auto_ack is set. */
void host_pump(void);
/* Send a command and nothing else: the controller handles it between two passes of its main loop (no pump
 * before; its answer is read by the next host_pump or host_call). */
void host_send(uint8_t id, const uint32_t *v);
/* Run time forward while pumping; returns when an event of type id has arrived (index into events) or -1. */
int host_wait_event(uint8_t id, uint32_t timeout_us);
/* The same, counting the events from index `start` on (host.nevents before a call: events its handling pushed). */
int host_wait_event_since(uint8_t id, uint32_t start, uint32_t timeout_us);
uint32_t host_count_events(uint8_t id);
/* Index of the most recent logged event of type id, or -1. */
int host_last_event(uint8_t id);

#endif
