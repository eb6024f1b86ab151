/* Trace lines (JSON, simulated-time stamped, cycle exact) and safety-violation reports. */
#include <stdarg.h>
#include "sim.h"
#include "sim_time.h"

double sim_us(void) { return (double)sim.avr->cycle * 1e6 / sim.avr->frequency; }

void trace_event(const char *fmt, ...)
{
    if (!sim.trace)
        return;
    va_list ap;
    fprintf(sim.trace, "{\"cycle\":%llu,\"t_us\":%.4f,", (unsigned long long)sim.avr->cycle, sim_us());
    va_start(ap, fmt);
    vfprintf(sim.trace, fmt, ap);
    va_end(ap);
    fputs("}\n", sim.trace);
    fflush(sim.trace);
}

void violation(const char *fmt, ...)
{
    char msg[256];
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(msg, sizeof(msg), fmt, ap);
    va_end(ap);
    sim.violations++;
    fprintf(stderr, "SAFETY VIOLATION at %.1f us: %s\n", sim_us(), msg);
    trace_event("\"ev\":\"violation\",\"what\":\"%s\"", msg);
}
