/* A controller program that replays event retransmissions, only for testing the simulator's safety monitor: a
 * resent BOOT must not end a running sequence in the monitor's eyes, and a resent STATE(RUNNING) after DONE must
 * not restart one. It sends the frames with the firmware core's own encoder. Never flash this to a dome. */
#include <avr/io.h>
#include <util/delay.h>
#include "frame.h"
#include "wiring.h"

static void uart_send(const uint8_t *b, uint8_t n)
{
    while (n--) {
        while (!(UCSR0A & _BV(UDRE0)))
            ;
        UDR0 = *b++;
    }
    while (!(UCSR0A & _BV(TXC0)))
        ;
    UCSR0A |= _BV(TXC0);
}

static void event(uint8_t seq, uint8_t msg, const uint8_t *payload, uint8_t n)
{
    uint8_t wire[FRAME_WIRE_MAX];
    uart_send(wire, frame_encode(seq, msg, payload, n, wire));
    _delay_ms(2); /* let the simulator's pty side see the bytes before the lamp */
}

static void spi(uint8_t b)
{
    SPDR = b;
    while (!(SPSR & _BV(SPIF)))
        ;
}

static void flash(uint8_t lamp)
{
    for (int8_t r = 7; r >= 0; r--)
        spi(r == lamp / 8 ? _BV(lamp % 8) : 0);
    PORTB |= _BV(LATCH_NUM);
    PORTB &= (uint8_t)~_BV(LATCH_NUM);
    PORTB &= (uint8_t)~_BV(OE_NUM);
    _delay_ms(1);
    PORTB |= _BV(OE_NUM);
    _delay_ms(100); /* well over the re-fire interval */
}

int main(void)
{
    DDRB |= _BV(PB0) | _BV(PB1) | _BV(PB2) | _BV(OE_NUM) | _BV(SRCLR_NUM);
    PORTB |= _BV(OE_NUM) | _BV(SRCLR_NUM);
    SPCR = _BV(SPE) | _BV(MSTR);
    UBRR0 = (uint16_t)(F_CPU / (8UL * HOST_BAUD) - 1);
    UCSR0A = _BV(U2X0);
    UCSR0C = _BV(UCSZ01) | _BV(UCSZ00);
    UCSR0B = _BV(TXEN0);

    const uint8_t boot[4] = {1, PROTO_VERSION, 7, 0};  /* power-on, boot_id 7 */
    const uint8_t running[5] = {STATE_RUNNING, 1, 0, 0, 0};
    const uint8_t done[5] = {STATE_DONE, 1, 0, 0, 0};
    _delay_ms(50);
    event(0, MSG_BOOT, boot, sizeof boot);
    event(1, MSG_STATE, running, sizeof running);
    flash(1);                                  /* allowed: a sequence runs */
    event(0, MSG_BOOT, boot, sizeof boot);     /* resent BOOT, then resent STATE, as events_poll does */
    flash(2);                                  /* still allowed: nothing restarted */
    event(1, MSG_STATE, running, sizeof running);
    event(2, MSG_STATE, done, sizeof done);
    event(1, MSG_STATE, running, sizeof running); /* an old STATE(RUNNING) resent after DONE */
    flash(3);                                  /* a violation: the sequence is over */
    for (;;)
        ;
}
