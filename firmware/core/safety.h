/* Flash-recycle and heat limits that hold whatever the host asks: per-lamp re-fire interval, duty budget. */
#ifndef SAFETY_H
#define SAFETY_H

#include <stdint.h>

void safety_init(uint32_t now_us);
/* Forget fires older than the re-fire interval (one lamp a call, in turn) and refill the duty budget; call often:
 * every lamp's record is looked at within PROTO_LAMP_COUNT calls, and must be before its elapsed time wraps. */
void safety_poll(uint32_t now_us);
/* 0 when lamp may fire now; otherwise the ms to wait, with *why set to ERROR_SAFETY_REFIRE or _DUTY. */
uint16_t safety_wait_ms(uint8_t lamp, uint32_t now_us, uint8_t *why);
/* Record a fire: starts the lamp's re-fire interval and spends one duty token. */
void safety_note_fire(uint8_t lamp, uint32_t t_us);

#endif
