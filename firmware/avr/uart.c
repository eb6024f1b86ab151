/* UART0 host link: interrupt-driven receive and transmit rings. */
#include <avr/interrupt.h>
#include <avr/io.h>
#include <util/atomic.h>
#include "board.h"
#include "pins.h"
#include "port.h"

#define RX_SIZE 128 /* powers of two: the index arithmetic relies on it */
#define TX_SIZE 256

static volatile uint8_t rx_buf[RX_SIZE], rx_head, rx_tail;
static volatile uint8_t tx_buf[TX_SIZE], tx_head, tx_tail;

void uart_init(void)
{
    /* Double speed first, then the divisor: the chip does not care about the order, but simavr works the bit rate
     * out when UBRR is written, from the U2X bit as it is then (set afterwards, it simulated half the rate). */
    UCSR0A = _BV(U2X0);
    UCSR0C = _BV(UCSZ01) | _BV(UCSZ00); /* 8N1 */
    UBRR0 = (uint16_t)(F_CPU / (8UL * HOST_BAUD) - 1);
    UCSR0B = _BV(RXEN0) | _BV(TXEN0) | _BV(RXCIE0);
}

/* A received byte. The vector takes it out of UDR0 (which clears the interrupt's cause) into GPIOR1, touching no
 * flags, and lets every other interrupt in before the ring's bookkeeping: run through with them held off, its 70
 * cycles held an X-sync edge that met it 4.4 us longer. The next byte is 20 us away, so the body has read GPIOR1
 * long before another could overwrite it, and cannot be entered twice. */
void __vector_rx_body(void) __attribute__((signal, used));
ISR(USART0_RX_vect, ISR_NAKED)
{
    __asm__ __volatile__(
        "push r24\n\t"
        "lds r24, %[udr]\n\t"
        "out %[byte], r24\n\t"
        "pop r24\n\t"
        "sei\n\t"
        "jmp __vector_rx_body\n\t"
        :: [udr] "i"(_SFR_MEM_ADDR(UDR0)), [byte] "I"(_SFR_IO_ADDR(RX_BYTE_GPIOR)));
}

void __vector_rx_body(void)
{
    uint8_t b = RX_BYTE_GPIOR;
    uint8_t next = (uint8_t)((rx_head + 1) & (RX_SIZE - 1));
    if (next != rx_tail) { /* on overflow the byte is lost; the frame CRC will catch it */
        rx_buf[rx_head] = b;
        rx_head = next;
    }
}

int16_t uart_getc(void)
{
    if (rx_tail == rx_head)
        return -1;
    uint8_t b = rx_buf[rx_tail];
    rx_tail = (uint8_t)((rx_tail + 1) & (RX_SIZE - 1));
    return b;
}

/* UCSR0B with the transmit interrupt off (what uart_init sets; UDRIE0 is the only bit changed after). */
#define UCSR0B_TX_IDLE (_BV(RXEN0) | _BV(TXEN0) | _BV(RXCIE0))

/* The transmit buffer is empty. The vector turns its own interrupt off by writing UCSR0B as a constant (ldi/sts
 * touch no flags) and lets every other interrupt in before sending the next byte: run through with them held off,
 * its 65 cycles held an X-sync edge that met it 4.3 us longer. The body turns the interrupt on again when it has
 * sent a byte; one that comes at once (the shift register took the byte, the buffer is empty again) sends one
 * more and finds the buffer full, so they nest two deep at most. */
void __vector_udre_body(void) __attribute__((signal, used));
ISR(USART0_UDRE_vect, ISR_NAKED)
{
    __asm__ __volatile__(
        "push r24\n\t"
        "ldi r24, %[idle]\n\t"
        "sts %[ucsrb], r24\n\t"
        "pop r24\n\t"
        "sei\n\t"
        "jmp __vector_udre_body\n\t"
        :: [idle] "M"(UCSR0B_TX_IDLE), [ucsrb] "i"(_SFR_MEM_ADDR(UCSR0B)));
}

void __vector_udre_body(void)
{
    if (tx_tail == tx_head)
        return; /* all sent: the interrupt stays off until port_serial_write turns it on */
    UDR0 = tx_buf[tx_tail];
    tx_tail = (uint8_t)(tx_tail + 1); /* TX_SIZE 256: wraps by itself */
    UCSR0B = UCSR0B_TX_IDLE | _BV(UDRIE0);
}

void port_serial_write(const uint8_t *buf, uint8_t len)
{
    for (uint8_t i = 0; i < len; i++) {
        while ((uint8_t)(tx_head + 1) == tx_tail)
            port_watchdog_kick(); /* the UART drains at 50 kB/s; waiting here is bounded */
        tx_buf[tx_head] = buf[i];
        ATOMIC_BLOCK(ATOMIC_FORCEON) {
            tx_head = (uint8_t)(tx_head + 1);
            UCSR0B |= _BV(UDRIE0);
        }
    }
}
