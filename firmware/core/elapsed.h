/* Elapsed time between two port_time_us() values, safe when `then` was captured after `now` was read. */
#ifndef ELAPSED_H
#define ELAPSED_H

#include <stdint.h>

/* An interrupt can capture a timestamp between the main loop's reading of `now` and its use, which makes
 * now - then "negative"; in u32 arithmetic that is four billion microseconds, which would end windows early
 * or raise alarms. Treat it as zero. Valid for intervals under 35 minutes. */
static inline uint32_t elapsed_us(uint32_t now, uint32_t then)
{
    uint32_t d = now - then;
    return (int32_t)d < 0 ? 0 : d;
}

#endif
