/* Modelling light: brightness, the automatic off after MODLIGHT_TIMEOUT_S, and the event when the firmware turns
 * it off. The rules that force it off (sequence, test fire, interlock, alarm) are the controller's, which knows
 * the state. */
#include "modlight.h"
#include "elapsed.h"
#include "events.h"
#include "port.h"
#include "proto_gen.h"
#include "settings.h"

static uint8_t level;
static uint8_t cause;
static uint32_t t_on;

static uint32_t timeout_us(void) { return settings_get(SETTING_MODLIGHT_TIMEOUT_S) * 1000000UL; }

void modlight_init(void)
{
    level = 0;
    cause = MODLIGHT_CAUSE_HOST;
    port_modlight(0);
}

void modlight_set(uint8_t lvl, uint32_t now_us)
{
    level = lvl > 100 ? 100 : lvl;
    cause = MODLIGHT_CAUSE_HOST;
    t_on = now_us;
    port_modlight(level);
}

void modlight_off(uint8_t why, uint32_t now_us)
{
    port_modlight(0); /* whatever the record says: the output is what must be off */
    if (!level)
        return;
    uint32_t v[NF_MODLIGHT_OFF];
    v[F_MODLIGHT_OFF_CAUSE] = why;
    v[F_MODLIGHT_OFF_LEVEL] = level;
    level = 0;
    cause = why;
    events_push(MSG_MODLIGHT_OFF, v, now_us); /* a full queue loses the event, not the off: GET_MODLIGHT tells */
}

void modlight_poll(uint32_t now_us)
{
    /* The longest timeout (an hour) is shorter than the clock's wrap (71.6 minutes). */
    if (level && elapsed_us(now_us, t_on) >= timeout_us())
        modlight_off(MODLIGHT_CAUSE_TIMEOUT, now_us);
}

uint8_t modlight_level(void) { return level; }

void modlight_state(uint32_t now_us, uint32_t *reply)
{
    uint32_t remaining = 0;
    if (level) {
        uint32_t on = elapsed_us(now_us, t_on), limit = timeout_us();
        remaining = on < limit ? (limit - on + 999999UL) / 1000000UL : 0;
    }
    reply[F_MODLIGHT_STATE_LEVEL] = level;
    reply[F_MODLIGHT_STATE_REMAINING_S] = remaining;
    reply[F_MODLIGHT_STATE_CAUSE] = cause;
}
