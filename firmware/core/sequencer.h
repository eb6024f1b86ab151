/* The capture sequencer: one state machine for sequences, single test fires and alarms. */
#ifndef SEQUENCER_H
#define SEQUENCER_H

#include <stdint.h>

struct seq_view {
    uint8_t state, alarm, phase, frame, frame_count;
    uint16_t seq_id;
};

void seq_init(uint32_t now_us);
void seq_poll(uint32_t now_us);
void seq_view(struct seq_view *v);

/* Command handlers: each returns an ERROR_* code and, for some, a detail word; a refused command changes nothing.
 * v[] holds the command's fields in table order, already range-checked. */
uint8_t seq_config(const uint32_t *v, uint16_t *detail);
uint8_t seq_load_frame(const uint32_t *v, uint16_t *detail);
uint8_t seq_load_lamps(const uint32_t *v, uint16_t *detail);   /* SEQ_LAMPS: frames sharing their limits */
uint8_t seq_load_ambient(const uint32_t *v, uint16_t *detail); /* SEQ_AMBIENT: a frame with no lamp fired */
uint8_t seq_get_frame(uint8_t index, uint32_t *reply);
uint8_t seq_digest(uint32_t *reply);                      /* CRC-16 of the loaded sequence */
uint8_t seq_start(uint16_t seq_id, uint32_t now_us, uint16_t *detail);
uint8_t seq_next(uint8_t frame, uint8_t action, uint32_t now_us, uint16_t *detail);
uint8_t seq_test_fire(uint8_t lamp, uint16_t pulse_us, uint16_t confirm_us, uint32_t now_us, uint16_t *detail);
uint8_t seq_clear_alarm(uint32_t now_us);
/* Stop everything, lamps off; a running sequence ends ABORTED. */
void seq_abort(uint32_t now_us);
/* Stop everything, lamps off, enter ALARM (alarm is an ALARM_* code). */
void seq_alarm(uint8_t alarm, uint32_t now_us);
/* Whether a sequence or a test fire is in progress (the host link watchdog only runs then). */
uint8_t seq_active(void);

#endif
