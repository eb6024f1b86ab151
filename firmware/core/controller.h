/* The controller core as a whole: what a port's main() calls. */
#ifndef CONTROLLER_H
#define CONTROLLER_H

#include <stdint.h>

#define FW_VERSION_MAJOR 0
#define FW_VERSION_MINOR 1
#define FW_VERSION_PATCH 0
#ifndef FW_BUILD_ID
#define FW_BUILD_ID 0UL
#endif

/* Lamps must already be off (the port does that first thing). reset_cause: RESET_CAUSE_* flags. */
void controller_init(uint8_t reset_cause);
/* One byte from the host link. */
void controller_rx(uint8_t byte);
/* The main loop's work: safety checks, sequencer, event retransmission. */
void controller_poll(void);

#endif
