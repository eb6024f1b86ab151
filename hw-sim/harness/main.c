/* domesim: the dome without the dome. Runs the unmodified firmware .elf in simavr, wires it to simulated lamps,
 * flashes, photodiode, interlock and camera, exposes UART0 as a pty, and locks simulated time to wall-clock
 * time (or a multiple of it). Prints "pty PATH" then "ready" on stdout; takes commands on stdin. */
#define _GNU_SOURCE
#include <fcntl.h>
#include <getopt.h>
#include <poll.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include <unistd.h>
#include "sim.h"
#include "sim_elf.h"
#include "sim_time.h"

struct sim sim;

static const struct camera_profile profiles[] = {
    {"fast", 5000, 20000, 30000},     /* tests: a few frames per second */
    {"dslr", 60000, 8000, 600000},    /* a DSLR at 1/125 s writing a large JPEG+raw to its card */
};

static double wall_s(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return ts.tv_sec + ts.tv_nsec * 1e-9;
}

static void usage(void)
{
    fprintf(stderr,
            "usage: domesim --elf FILE [--pty-link PATH] [--trace FILE] [--time-scale X] [--camera fast|dslr]\n"
            "               [--noise RATE] [--seed N] [--dead-lamp K]... [--interlock-open] [--flash-us US] [--flash-delay-us US]\n"
            "               [--flash-tau-us US] [--flash-ref-us US]\n"
            "               [--min-refire-ms MS] [--max-seconds S] [--fault NAME[:key=value,...]]...\n"
            "               [--control FIFO] [--camera-notify FIFO]\n"
            "faults (frame = camera trigger index from 0): misfire:lamp=K[,frame=F] double-flash:lamp=K|frame=F\n"
            "  late-xsync:[frame=F,]us=N no-xsync:frame=F camera-busy:frame=F brownout:frame=F\n"
            "  interlock:frame=F[,close_ms=T] serial-noise:rate=R[,seed=S] miswired:lamp=K,to=J\n"
            "commands (stdin or --control): interlock 0|1, camera-busy 0|1, dead K, alive K, trigger, noise RATE, quit\n");
}

static void command(char *line)
{
    char word[32];
    double arg = 0;
    int n = sscanf(line, "%31s %lf", word, &arg);
    if (n < 1)
        return;
    if (!strcmp(word, "interlock") && n == 2)
        board_set_interlock(arg != 0);
    else if (!strcmp(word, "camera-busy") && n == 2)
        sim.cam_busy_forced = arg != 0;
    else if (!strcmp(word, "dead") && n == 2 && arg >= 0 && arg < LAMPS)
        sim.dead[(int)arg] = 1;
    else if (!strcmp(word, "alive") && n == 2 && arg >= 0 && arg < LAMPS)
        sim.dead[(int)arg] = 0;
    else if (!strcmp(word, "trigger"))
        camera_trigger();
    else if (!strcmp(word, "noise") && n == 2)
        sim.noise_rate = arg;
    else if (!strcmp(word, "quit"))
        sim.quit = 1;
    else {
        fprintf(stderr, "domesim: unknown command: %s", line);
        return;
    }
    trace_event("\"ev\":\"command\",\"what\":\"%s\",\"arg\":%g", word, arg);
}

struct line_input { int fd, is_fifo; char buf[256]; size_t len; };

/* Commands arrive on stdin (from the parent) and on the optional --control FIFO (from any process). */
static void poll_commands(struct line_input *in)
{
    char *buf = in->buf;
    ssize_t n = read(in->fd, buf + in->len, sizeof(in->buf) - 1 - in->len);
    if (n == 0) {
        if (!in->is_fifo)
            sim.quit = 1; /* the parent went away; a FIFO merely has no writer right now */
        return;
    }
    if (n < 0)
        return;
    size_t len = in->len;
    len += (size_t)n;
    buf[len] = 0;
    char *nl;
    while ((nl = strchr(buf, '\n'))) {
        *nl = 0;
        size_t used = (size_t)(nl + 1 - buf);
        command(buf);
        memmove(buf, nl + 1, len - used + 1);
        len -= used;
    }
    if (len == sizeof(in->buf) - 1)
        len = 0;
    in->len = len;
}

int main(int argc, char **argv)
{
    const char *elf = NULL, *link = NULL, *trace = NULL, *control = NULL, *notify = NULL;
    double max_seconds = 0;
    sim.time_scale = 1.0;
    sim.cam = profiles[0];
    sim.cam_enabled = 1;
    sim.interlock_closed = 1;
    sim.flash_delay_us = 20;
    sim.flash_us = 3000;
    sim.flash_tau_us = 400;
    sim.flash_ref_us = 503;   /* the light of a 500 us pulse: the firmware's gate closes 3 us after its time */
    sim.max_pulse_us = 10000;
    sim.min_refire_ms = 100;
    sim.camera_notify_fd = -1;
    static struct option opts[] = {
        {"elf", 1, 0, 'e'}, {"pty-link", 1, 0, 'p'}, {"trace", 1, 0, 't'}, {"time-scale", 1, 0, 's'},
        {"camera", 1, 0, 'c'}, {"noise", 1, 0, 'n'}, {"seed", 1, 0, 'S'}, {"dead-lamp", 1, 0, 'd'},
        {"interlock-open", 0, 0, 'i'}, {"flash-us", 1, 0, 'f'}, {"flash-delay-us", 1, 0, 'D'},
        {"flash-tau-us", 1, 0, 'T'}, {"flash-ref-us", 1, 0, 'R'}, {"min-refire-ms", 1, 0, 'r'},
        {"max-seconds", 1, 0, 'm'}, {"fault", 1, 0, 'F'}, {"control", 1, 0, 'C'},
        {"camera-notify", 1, 0, 'N'}, {"help", 0, 0, 'h'}, {0, 0, 0, 0}};
    int o;
    faults_init();
    while ((o = getopt_long(argc, argv, "", opts, NULL)) != -1) {
        switch (o) {
        case 'e': elf = optarg; break;
        case 'p': link = optarg; break;
        case 't': trace = optarg; break;
        case 's': sim.time_scale = atof(optarg); break;
        case 'c':
            if (!strcmp(optarg, "fast")) sim.cam = profiles[0];
            else if (!strcmp(optarg, "dslr")) sim.cam = profiles[1];
            else { fprintf(stderr, "domesim: unknown camera profile %s (fast, dslr)\n", optarg); return 2; }
            break;
        case 'n': sim.noise_rate = atof(optarg); break;
        case 'S': sim.noise_seed = (uint32_t)strtoul(optarg, NULL, 0); break;
        case 'd': if (atoi(optarg) >= 0 && atoi(optarg) < LAMPS) sim.dead[atoi(optarg)] = 1; break;
        case 'i': sim.interlock_closed = 0; break;
        case 'f': sim.flash_us = (uint32_t)atoi(optarg); break;
        case 'D': sim.flash_delay_us = (uint32_t)atoi(optarg); break;
        case 'T': sim.flash_tau_us = (uint32_t)atoi(optarg); break;
        case 'R': sim.flash_ref_us = (uint32_t)atoi(optarg); break;
        case 'r': sim.min_refire_ms = (uint32_t)atoi(optarg); break;
        case 'm': max_seconds = atof(optarg); break;
        case 'F': if (faults_parse(optarg)) return 2; break;
        case 'C': control = optarg; break;
        case 'N': notify = optarg; break;
        default: usage(); return o == 'h' ? 0 : 2;
        }
    }
    if (!elf) {
        usage();
        return 2;
    }
    elf_firmware_t fw = {0};
    if (elf_read_firmware(elf, &fw)) {
        fprintf(stderr, "domesim: cannot read firmware %s (run `make firmware`)\n", elf);
        return 1;
    }
    sim.avr = avr_make_mcu_by_name("atmega2560");
    if (!sim.avr) {
        fprintf(stderr, "domesim: simavr has no atmega2560 core\n");
        return 1;
    }
    avr_init(sim.avr);
    sim.avr->frequency = 16000000;
    sim.avr->log = 1;
    avr_load_firmware(sim.avr, &fw);
    if (trace && !(sim.trace = fopen(trace, "w"))) {
        perror(trace);
        return 1;
    }
    monitor_reset();
    board_init();
    camera_init();
    modlight_reset();
    int link_fd = hostlink_init(link);
    if (link_fd < 0) {
        perror("domesim: pty");
        return 1;
    }
    static struct line_input in_stdin = {.fd = 0}, in_fifo = {.fd = -1, .is_fifo = 1};
    fcntl(0, F_SETFL, fcntl(0, F_GETFL) | O_NONBLOCK);
    if (control && (in_fifo.fd = open(control, O_RDONLY | O_NONBLOCK)) < 0) {
        perror(control);
        return 1;
    }
    /* Read-write, so that opening it waits for no reader, and a write with nobody reading is no error. */
    if (notify && (sim.camera_notify_fd = open(notify, O_RDWR | O_NONBLOCK)) < 0) {
        perror(notify);
        return 1;
    }
    printf("ready\n");
    fflush(stdout);

    double t0 = wall_s();
    avr_cycle_count_t check_every = 1600; /* 100 us of simulated time */
    avr_cycle_count_t next_check = check_every;
    int state = cpu_Running;
    while (!sim.quit && state != cpu_Done && state != cpu_Crashed) {
        state = avr_run(sim.avr);
        if (sim.reset_pending) {
            sim.reset_pending = 0;
            faults_brownout();
            state = sim.avr->state;
        }
        if (sim.avr->cycle < next_check)
            continue;
        next_check = sim.avr->cycle + check_every;
        modlight_sample();
        hostlink_poll();
        double sim_s = (double)sim.avr->cycle / sim.avr->frequency;
        if (sim.avr->cycle % 16000 < check_every) { /* every simulated millisecond */
            poll_commands(&in_stdin);
            if (in_fifo.fd >= 0)
                poll_commands(&in_fifo);
        }
        if (max_seconds > 0 && sim_s >= max_seconds)
            break;
        if (sim.time_scale > 0) {
            double ahead = sim_s / sim.time_scale - (wall_s() - t0);
            /* At most 0.1 ms ahead of the wall clock (plus a check's 0.1 ms): the host's bytes go in at the
             * simulated time reached when they arrive, so a lead is latency on every command. Allowed 0.5 ms,
             * it added 0.15 ms to every frame of a session (camera ready -> release), 10 ms in 67 frames. */
            if (ahead > 0.0001) {
                /* Sleep until simulated time is due, or until the host writes: its bytes go in at once rather
                 * than after the sleep (which added a quarter of a millisecond to every command on average). */
                struct timespec ts = {0, (long)(ahead * 1e9)};
                struct pollfd pf = {.fd = link_fd, .events = POLLIN};
                if (hostlink_idle())
                    ppoll(&pf, 1, &ts, NULL);
                else
                    nanosleep(&ts, NULL); /* (bytes held back by flow control: the pty stays readable) */
            }
        }
    }
    if (state == cpu_Crashed)
        fprintf(stderr, "domesim: the firmware crashed at pc 0x%x\n", sim.avr->pc);
    trace_event("\"ev\":\"end\",\"resets\":%u,\"violations\":%u,\"bytes_in\":%llu,\"bytes_out\":%llu,\"corrupted\":%llu,"
                "\"dropped\":%llu", sim.resets, sim.violations, (unsigned long long)sim.bytes_in,
                (unsigned long long)sim.bytes_out, (unsigned long long)sim.corrupted,
                (unsigned long long)sim.dropped);
    fprintf(stderr, "domesim: %.3f s simulated, %u safety violations\n",
            (double)sim.avr->cycle / sim.avr->frequency, sim.violations);
    if (sim.trace)
        fclose(sim.trace);
    return state == cpu_Crashed ? 3 : sim.violations ? 4 : 0;
}
