/* The host link: UART0 <-> a pseudo-terminal the host opens like /dev/ttyACM0, with optional byte
 * corruption and drops (fault serial-noise) in both directions. */
#define _GNU_SOURCE
#include <errno.h>
#include <fcntl.h>
#include <stdlib.h>
#include <string.h>
#include <termios.h>
#include <unistd.h>
#include "sim.h"
#include "avr_uart.h"

static int master = -1, slave_keep = -1;
static avr_irq_t *uart_in;
static int xoff;
static uint8_t pending[4096];
static size_t pending_len, pending_pos;

/* xorshift32: deterministic noise from --seed */
static uint32_t rnd(void)
{
    uint32_t x = sim.noise_seed ? sim.noise_seed : 2463534242u;
    x ^= x << 13; x ^= x >> 17; x ^= x << 5;
    return sim.noise_seed = x;
}

/* 0: pass, 1: corrupt (one bit flipped), 2: drop */
static int noise(void)
{
    if (sim.noise_rate <= 0)
        return 0;
    double u = rnd() / 4294967296.0;
    if (u >= sim.noise_rate)
        return 0;
    return (rnd() & 1) ? 1 : 2;
}

static void on_uart_out(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq; (void)param;
    uint8_t b = (uint8_t)value;
    sim.bytes_out++;
    monitor_to_host(b);
    switch (noise()) {
    case 1: b ^= (uint8_t)(1u << (rnd() & 7)); sim.corrupted++; break;
    case 2: sim.dropped++; return;
    }
    if (write(master, &b, 1) < 0 && errno != EAGAIN)
        perror("pty write");
}

static void on_xon(struct avr_irq_t *irq, uint32_t value, void *param) { (void)irq; (void)value; (void)param; xoff = 0; }
static void on_xoff(struct avr_irq_t *irq, uint32_t value, void *param) { (void)irq; (void)value; (void)param; xoff = 1; }

int hostlink_init(const char *link_path)
{
    master = posix_openpt(O_RDWR | O_NOCTTY);
    if (master < 0 || grantpt(master) || unlockpt(master))
        return -1;
    const char *name = ptsname(master);
    /* Raw mode on the terminal side, and keep it open so the master never sees a hang-up between clients. */
    slave_keep = open(name, O_RDWR | O_NOCTTY);
    struct termios t;
    if (slave_keep >= 0 && tcgetattr(slave_keep, &t) == 0) {
        cfmakeraw(&t);
        tcsetattr(slave_keep, TCSANOW, &t);
    }
    fcntl(master, F_SETFL, fcntl(master, F_GETFL) | O_NONBLOCK);
    if (link_path) {
        unlink(link_path);
        if (symlink(name, link_path))
            perror("symlink");
    }
    uint32_t flags = 0;
    avr_ioctl(sim.avr, AVR_IOCTL_UART_GET_FLAGS('0'), &flags);
    flags &= ~AVR_UART_FLAG_STDIO; /* bytes go to the pty, not to the console */
    avr_ioctl(sim.avr, AVR_IOCTL_UART_SET_FLAGS('0'), &flags);
    uart_in = avr_io_getirq(sim.avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_INPUT);
    avr_irq_register_notify(avr_io_getirq(sim.avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT), on_uart_out, NULL);
    avr_irq_register_notify(avr_io_getirq(sim.avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XON), on_xon, NULL);
    avr_irq_register_notify(avr_io_getirq(sim.avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XOFF), on_xoff, NULL);
    printf("pty %s\n", name);
    fflush(stdout);
    return master;
}

void hostlink_poll(void)
{
    if (pending_pos == pending_len) {
        ssize_t n = read(master, pending, sizeof(pending));
        pending_len = n > 0 ? (size_t)n : 0;
        pending_pos = 0;
    }
    while (!xoff && pending_pos < pending_len) {
        uint8_t b = pending[pending_pos++];
        sim.bytes_in++;
        switch (noise()) {
        case 1: b ^= (uint8_t)(1u << (rnd() & 7)); sim.corrupted++; break;
        case 2: sim.dropped++; continue;
        }
        monitor_from_host(b); /* what the controller really receives */
        avr_raise_irq(uart_in, b);
    }
}

int hostlink_idle(void) { return pending_pos == pending_len; }
