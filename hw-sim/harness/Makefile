# domesim, the simulated dome: links Debian's libsimavr. Built by the top-level `make sim`.
BUILD := ../../build/hw-sim
# The firmware core's frame decoder (hardware-free C) lets the safety monitor read the link.
CORE := ../../firmware/core
CORE_SRC := $(CORE)/frame.c $(CORE)/cobs.c $(CORE)/crc16.c
CFLAGS := -std=gnu11 -O2 -g -Wall -Wextra -Werror -I../../firmware/avr -I$(CORE) $(shell pkg-config --cflags simavr)
LDLIBS := $(shell pkg-config --libs simavr) -lelf -lpthread -lutil -lm

$(BUILD)/domesim: $(wildcard *.c *.h) ../../firmware/avr/wiring.h $(CORE_SRC) $(wildcard $(CORE)/*.h)
	@mkdir -p $(BUILD)
	$(CC) $(CFLAGS) -o $@ $(filter %.c,$^) $(LDLIBS)

# A deliberately unsafe program for the safety monitor's own test (tests/test_safety_monitor.py).
$(BUILD)/unsafe.elf: ../tests/unsafe_firmware.c ../../firmware/avr/wiring.h
	@mkdir -p $(BUILD)
	avr-gcc -mmcu=atmega2560 -DF_CPU=16000000UL -Os -I../../firmware/avr -o $@ $<

# Replayed event retransmissions, for the monitor's test that a resent BOOT or STATE is not taken as news.
$(BUILD)/resend.elf: ../tests/resend_firmware.c ../../firmware/avr/wiring.h $(CORE_SRC) $(wildcard $(CORE)/*.h)
	@mkdir -p $(BUILD)
	avr-gcc -mmcu=atmega2560 -DF_CPU=16000000UL -Os -I../../firmware/avr -I$(CORE) -o $@ $(filter %.c,$^)

# A flash confirmed across a timer overflow, for the clock's test (tests/test_clock_race.py).
AVR := ../../firmware/avr
$(BUILD)/clock_race.elf: ../tests/clock_race_firmware.c $(addprefix $(AVR)/,clock.c lamps.c uart.c watchdog.c) \
                         $(wildcard $(AVR)/*.h $(CORE)/*.h)
	@mkdir -p $(BUILD)
	avr-gcc -mmcu=atmega2560 -DF_CPU=16000000UL -Os -I$(AVR) -I$(CORE) -o $@ $(filter %.c,$^)

all: $(BUILD)/domesim $(BUILD)/unsafe.elf $(BUILD)/resend.elf $(BUILD)/clock_race.elf
.DEFAULT_GOAL := all
