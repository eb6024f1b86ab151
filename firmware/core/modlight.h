/* Modelling light: the continuous LED the operator frames and focuses by, and its automatic off. */
#ifndef MODLIGHT_H
#define MODLIGHT_H

#include <stdint.h>

void modlight_init(void);
/* Set the brightness (0-100 %; 0 = off) on the host's word. The caller has checked that it may be on. */
void modlight_set(uint8_t level, uint32_t now_us);
/* Off by the firmware's own rule (MODLIGHT_CAUSE_*): a MODLIGHT_OFF event tells the host. Nothing if already off. */
void modlight_off(uint8_t cause, uint32_t now_us);
/* The automatic off after MODLIGHT_TIMEOUT_S. */
void modlight_poll(uint32_t now_us);
uint8_t modlight_level(void);
/* MODLIGHT_STATE's fields: level, seconds until the automatic off, cause. */
void modlight_state(uint32_t now_us, uint32_t *reply);

#endif
