/* Safety rules. Elapsed times use wrapping u32 arithmetic; stale records are dropped before they could wrap. */
#include "safety.h"
#include "elapsed.h"
#include "proto_gen.h"
#include "settings.h"

static uint32_t last_fire[PROTO_LAMP_COUNT];
static uint8_t recent[PROTO_LAMP_COUNT / 8]; /* bit set: last_fire is within the re-fire interval */
static uint8_t tokens;
static uint8_t sweep;                         /* the lamp safety_poll looks at next */
static uint32_t t_refill;
/* A reset forgets when each lamp last fired, and the host may fire again at once (a brown-out mid-sequence: the
 * host reloads the rest and starts it within milliseconds). Any lamp may have fired just before the reset, so
 * none fires until the compiled-in floor interval has passed since boot. */
static uint8_t boot_hold;
static uint32_t t_boot;

/* A lowered DUTY_BURST takes effect at once, not at the next refill. */
static void clamp_tokens(void)
{
    uint8_t burst = (uint8_t)settings_get(SETTING_DUTY_BURST);
    if (tokens > burst)
        tokens = burst;
}

static uint32_t refire_us(void) { return settings_get(SETTING_MIN_REFIRE_MS) * 1000UL; }
static uint32_t refill_us(void) { return settings_get(SETTING_DUTY_REFILL_MS) * 1000UL; }

void safety_init(uint32_t now_us)
{
    for (uint8_t i = 0; i < sizeof(recent); i++)
        recent[i] = 0;
    tokens = (uint8_t)settings_get(SETTING_DUTY_BURST);
    t_refill = now_us;
    boot_hold = 1;
    t_boot = now_us;
}

void safety_poll(uint32_t now_us)
{
    if (boot_hold && elapsed_us(now_us, t_boot) >= PROTO_MIN_REFIRE_FLOOR_MS * 1000UL)
        boot_hold = 0;
    /* One lamp a pass: a record only has to go before its elapsed time wraps (71 minutes), and every lamp is
     * looked at within 64 passes of the main loop. A sweep of all 64 took a quarter of a millisecond at 16 MHz,
     * on every pass: it was most of the wait between a NEXT arriving and the next release. */
    uint8_t lamp = sweep;
    sweep = (uint8_t)((sweep + 1) % PROTO_LAMP_COUNT);
    uint8_t bit = (uint8_t)(1 << (lamp & 7));
    if ((recent[lamp >> 3] & bit) && elapsed_us(now_us, last_fire[lamp]) >= refire_us())
        recent[lamp >> 3] &= (uint8_t)~bit;
    uint8_t burst = (uint8_t)settings_get(SETTING_DUTY_BURST);
    if (tokens >= burst) {
        tokens = burst; /* the budget is full: the refill clock starts at the next fire */
        t_refill = now_us;
        return;
    }
    uint32_t step = refill_us(), elapsed = elapsed_us(now_us, t_refill);
    if (elapsed >= step) {
        uint32_t n = elapsed / step;
        tokens = (uint8_t)((tokens + n >= burst) ? burst : tokens + n);
        t_refill += n * step;
    }
}

uint16_t safety_wait_ms(uint8_t lamp, uint32_t now_us, uint8_t *why)
{
    uint32_t wait_us = 0;
    *why = ERROR_NONE;
    if (lamp >= PROTO_LAMP_COUNT)
        return 0xFFFF;
    if (recent[lamp >> 3] & (1 << (lamp & 7))) {
        uint32_t elapsed = elapsed_us(now_us, last_fire[lamp]), interval = refire_us();
        if (elapsed < interval) {
            wait_us = interval - elapsed;
            *why = ERROR_SAFETY_REFIRE;
        }
    }
    if (boot_hold) {
        uint32_t since = elapsed_us(now_us, t_boot), floor_us = PROTO_MIN_REFIRE_FLOOR_MS * 1000UL;
        if (since < floor_us && floor_us - since > wait_us) {
            wait_us = floor_us - since;
            *why = ERROR_SAFETY_REFIRE;
        }
    }
    clamp_tokens();
    if (wait_us == 0 && tokens == 0) {
        uint32_t elapsed = elapsed_us(now_us, t_refill), step = refill_us();
        wait_us = elapsed < step ? step - elapsed : 1;
        *why = ERROR_SAFETY_DUTY;
    }
    if (wait_us == 0)
        return 0;
    uint32_t ms = (wait_us + 999) / 1000;
    return (uint16_t)(ms > 0xFFFF ? 0xFFFF : ms);
}

void safety_note_fire(uint8_t lamp, uint32_t t_us)
{
    if (lamp >= PROTO_LAMP_COUNT)
        return;
    last_fire[lamp] = t_us;
    recent[lamp >> 3] |= (uint8_t)(1 << (lamp & 7));
    clamp_tokens();
    if (tokens > 0)
        tokens--;
}
