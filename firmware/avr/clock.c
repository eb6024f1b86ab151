/* Timer 4: the microsecond clock, X-sync input capture (ICP4) that fires the armed lamp, and the pulse end
 * (compare A). Timer 5 runs in step with it for the photodiode's input capture (ICP5). 0.5 us per tick. */
#include <avr/interrupt.h>
#include <avr/io.h>
#include <util/atomic.h>
#include "board.h"
#include "pins.h"
#include "port.h"

static volatile uint32_t overflows;
static volatile uint16_t pulse_ticks;
static volatile uint16_t t5_offset;      /* TCNT4 - TCNT5, constant once both run */
static volatile struct sync_capture cap;
/* Changed by every interrupt that writes cap, after writing: port_sync_read copies cap with interrupts on (a copy
 * with them off held an X-sync edge, and so the flash, up to 4 us) and copies again if one ran meanwhile. */
static volatile uint8_t cap_gen;

/* Ticks to microseconds: 2^16 ticks per overflow = 2^15 us. Wraps at 2^32 us as port.h promises. Put together
 * from bytes: (ovf << 15) + (ticks >> 1) compiles to a 15-step shift loop, 75 cycles on every clock read and in
 * the timer interrupts. The low half is the overflow count's lowest bit over the ticks' top 15 bits. */
static inline uint32_t to_us(uint32_t ovf, uint16_t ticks)
{
    return (uint32_t)(uint16_t)(ovf >> 1) << 16 | (uint16_t)(((uint16_t)ovf & 1u) << 15 | ticks >> 1);
}

/* The overflow count that belongs to a tick value of TCNT4 just read, interrupts off. An overflow is pending while
 * its flag is up, and also while its interrupt, which has cleared the flag, has not yet stored the count (an
 * interrupt that cut into it is reading). */
static inline uint32_t ovf_for(uint16_t ticks)
{
    uint32_t ovf = overflows;
    if (((TIFR4 & _BV(TOV4)) || (FLAGS_GPIOR & _BV(OVF_PENDING_BIT))) && ticks < 0x8000)
        ovf++;
    return ovf;
}

/* The overflow count for a tick value captured at most half a period ago (ICR4, ICR5), read while interrupts are
 * off. It holds whichever interrupt ran first: the overflow's outranks the photodiode's capture, so with both
 * pending it has already counted an overflow that came after the capture (which ovf_for, seeing no pending flag,
 * would add to it). */
static inline uint32_t ovf_for_past(uint16_t ticks)
{
    uint16_t now = TCNT4;
    uint32_t ovf = ovf_for(now);
    if (ticks > now)
        ovf--; /* captured before the last overflow */
    return ovf;
}

void clock_init(void)
{
    TCCR4A = 0;
    TCCR5A = 0;
    TCCR4B = 0; /* ICES4 = 0: X-sync on the falling edge; no noise canceller (it would add 4 cycles) */
    TCCR5B = _BV(ICES5); /* photodiode on the rising edge */
    XSYNC_PORT |= _BV(XSYNC_BIT);
    GTCCR = _BV(TSM) | _BV(PSRSYNC); /* hold the shared prescaler so both timers start on the same tick */
    TCNT4 = 0;
    TCNT5 = 0;
    TCCR4B |= _BV(CS41);
    TCCR5B |= _BV(CS51);
    GTCCR = 0;
    ATOMIC_BLOCK(ATOMIC_FORCEON) {
        t5_offset = (uint16_t)(TCNT4 - TCNT5);
    }
    TIFR4 = _BV(ICF4) | _BV(TOV4) | _BV(OCF4A);
    TIFR5 = _BV(ICF5);
    TIMSK4 = _BV(TOIE4) | _BV(ICIE4);
    TIMSK5 = _BV(ICIE5);
}

/* The overflow count. Its interrupt lets every other one in at once: run through with them held off, its 57
 * cycles (the registers a 32-bit add needs, saved and restored) held an X-sync edge that met it 3.6 us longer.
 * The first instruction marks the overflow pending, for ovf_for, before interrupts are turned on; only the
 * count's store and the mark's clearing are done with them off (10 cycles). */
void __vector_overflow_body(void) __attribute__((signal, used));
ISR(TIMER4_OVF_vect, ISR_NAKED)
{
    __asm__ __volatile__(
        "sbi %[gpior], %[pending]\n\t"
        "sei\n\t"
        "jmp __vector_overflow_body\n\t"
        :: [gpior] "I"(_SFR_IO_ADDR(FLAGS_GPIOR)), [pending] "I"(OVF_PENDING_BIT));
}

void __vector_overflow_body(void)
{
    uint32_t next = overflows + 1;
    cli();
    overflows = next;
    FLAGS_GPIOR &= (uint8_t)~_BV(OVF_PENDING_BIT);
    sei(); /* (the registers are restored with interrupts on; reti sets the flag again, as it is) */
}

uint32_t port_time_us(void)
{
    uint16_t ticks;
    uint32_t ovf;
    if (!(SREG & _BV(SREG_I))) { /* interrupts already off: the overflow's cannot run, ovf_for sees its flag */
        ticks = TCNT4;
        return to_us(ovf_for(ticks), ticks);
    }
    /* With interrupts on, none are turned off here: an X-sync edge that met this read with them off waited up to
     * 1.5 us for its lamp, and the main loop reads the clock on every pass. The overflow interrupt runs as soon
     * as TCNT4 wraps, so an overflow count that reads the same before and after TCNT4 belongs to it; and the
     * Timer 4 interrupts that use its 16-bit registers (and so the high-byte latch TCNT4 is read through) change
     * cap_gen, so a read they cut into is done again. */
    uint8_t gen;
    do {
        gen = cap_gen;
        ovf = overflows;
        ticks = TCNT4;
    } while (ovf != overflows || gen != cap_gen);
    return to_us(ovf, ticks);
}

/* Open the gate and schedule its closing; interrupts are off. */
static void pulse_started(uint16_t now_ticks)
{
    cap.fired = 1;
    cap.t_fire = to_us(ovf_for(now_ticks), now_ticks);
    OCR4A = (uint16_t)(now_ticks + pulse_ticks);
    /* Writing a one to OCF4A clears that flag alone on the chip. simavr before 1.7 (Debian 12 has 1.6; its issue
     * 414) clears a pending TOV4 with it too, and the overflow was never counted: the controller's clock fell
     * 32.768 ms behind for good, in one to three of 40 runs of 192 frames. So an overflow pending here and gone after
     * the write is counted here, as its interrupt would have (interrupts are off: it cannot be halfway through). */
    uint8_t overflow_pending = TIFR4 & _BV(TOV4);
    TIFR4 = _BV(OCF4A);
    if (overflow_pending && !(TIFR4 & _BV(TOV4)))
        overflows++;
    TIMSK4 |= _BV(OCIE4A);
    /* A pulse so short that the timer has passed its end already (10 us is 160 cycles, about what the capture
     * interrupt takes to get here) would otherwise last until the timer came round again, 32 ms: it ends now, a
     * few microseconds late. (Interrupts are off: the compare cannot come in between.) */
    uint16_t t = TCNT4;
    if ((uint16_t)(t - now_ticks) >= pulse_ticks) {
        OE_PORT |= _BV(OE_BIT);
        TIMSK4 &= (uint8_t)~_BV(OCIE4A);
        TIFR4 = _BV(OCF4A);
        cap.ended = 1;
        cap.t_end = to_us(ovf_for(t), t);
    }
}

/* TCNT4 latched right after the gate opened (by the vector below): the true fire time, to one tick. */
volatile uint16_t fire_ticks;

/* X-sync: the vector itself opens the gate when armed, in its first instructions and without touching SREG
 * (sbic/cbi), so the lamp lights about 11 cycles (0.7 us) after the edge; then it latches TCNT4 (r24 saved
 * around it, lds/sts leave SREG alone) and the bookkeeping follows in C. */
/* A "signal" function (saves what it uses, ends in reti); GCC wants such names to start with __vector. */
void __vector_xsync_body(void) __attribute__((signal, used));
ISR(TIMER4_CAPT_vect, ISR_NAKED)
{
    __asm__ __volatile__(
        "sbic %[gpior], %[armed]\n\t"
        "cbi %[oe_port], %[oe_bit]\n\t"
        "push r24\n\t"
        "lds r24, %[tcnt_l]\n\t"
        "sts fire_ticks, r24\n\t"
        "lds r24, %[tcnt_h]\n\t"
        "sts fire_ticks+1, r24\n\t"
        "pop r24\n\t"
        "jmp __vector_xsync_body\n\t"
        :: [gpior] "I"(_SFR_IO_ADDR(FLAGS_GPIOR)), [armed] "I"(ARMED_BIT),
           [oe_port] "I"(_SFR_IO_ADDR(OE_PORT)), [oe_bit] "I"(OE_BIT),
           [tcnt_l] "i"(_SFR_MEM_ADDR(TCNT4L)), [tcnt_h] "i"(_SFR_MEM_ADDR(TCNT4H)));
}

void __vector_xsync_body(void)
{
    uint16_t icr = ICR4;
    if (cap.xsync_count++ == 0)
        cap.t_xsync = to_us(ovf_for_past(icr), icr);
    if (FLAGS_GPIOR & _BV(ARMED_BIT)) {
        FLAGS_GPIOR &= (uint8_t)~_BV(ARMED_BIT);
        pulse_started(fire_ticks);
    }
    cap_gen++;
}

/* The hardware timer ends every pulse, whatever the main loop is doing. */
ISR(TIMER4_COMPA_vect)
{
    OE_PORT |= _BV(OE_BIT);
    TIMSK4 &= (uint8_t)~_BV(OCIE4A);
    uint16_t ticks = TCNT4;
    cap.ended = 1;
    cap.t_end = to_us(ovf_for(ticks), ticks);
    cap_gen++;
}

ISR(TIMER5_CAPT_vect)
{
    uint16_t t4 = (uint16_t)(ICR5 + t5_offset);
    if (!cap.fired)
        return; /* light before the fire is not a confirmation */
    if (cap.confirm_count++ == 0)
        cap.t_confirm = to_us(ovf_for_past(t4), t4);
    cap_gen++;
}

void port_fire_arm(uint16_t pulse_us)
{
    ATOMIC_BLOCK(ATOMIC_FORCEON) {
        pulse_ticks = (uint16_t)(pulse_us * 2u);
        FLAGS_GPIOR |= _BV(ARMED_BIT);
    }
}

void port_fire_now(uint16_t pulse_us)
{
    ATOMIC_BLOCK(ATOMIC_FORCEON) {
        pulse_ticks = (uint16_t)(pulse_us * 2u);
        OE_PORT &= (uint8_t)~_BV(OE_BIT);
        pulse_started(TCNT4);
    }
}

void port_lamps_off(void)
{
    ATOMIC_BLOCK(ATOMIC_FORCEON) {
        OE_PORT |= _BV(OE_BIT);
        FLAGS_GPIOR &= (uint8_t)~_BV(ARMED_BIT);
        TIMSK4 &= (uint8_t)~_BV(OCIE4A);
        if (cap.fired && !cap.ended) {
            uint16_t ticks = TCNT4;
            cap.ended = 1;
            cap.t_end = to_us(ovf_for(ticks), ticks);
        }
    }
    port_lamp_select(0xFF); /* no such lamp: shifts zeros */
}

uint8_t port_outputs_on(void) { return !(OE_PORT & _BV(OE_BIT)); }

void port_sync_read(struct sync_capture *c)
{
    uint8_t gen;
    do {
        gen = cap_gen;
        c->xsync_count = cap.xsync_count;
        c->t_xsync = cap.t_xsync;
        c->fired = cap.fired;
        c->t_fire = cap.t_fire;
        c->ended = cap.ended;
        c->t_end = cap.t_end;
        c->confirm_count = cap.confirm_count;
        c->t_confirm = cap.t_confirm;
    } while (gen != cap_gen);
}

uint8_t port_sync_fired(void) { return cap.fired; }

void port_sync_reset(void)
{
    ATOMIC_BLOCK(ATOMIC_FORCEON) {
        cap.xsync_count = cap.fired = cap.ended = cap.confirm_count = 0;
        cap.t_xsync = cap.t_fire = cap.t_end = cap.t_confirm = 0;
    }
}
