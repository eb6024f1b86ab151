# domesim, the simulated dome: links Debian's libsimavr. Built by the top-level `make sim`.
BUILD := ../../build/hw-sim
CFLAGS := -std=gnu11 -O2 -g -Wall -Wextra -Werror -I../../firmware/avr $(shell pkg-config --cflags simavr)
LDLIBS := $(shell pkg-config --libs simavr) -lelf -lpthread -lutil

$(BUILD)/domesim: $(wildcard *.c *.h) ../../firmware/avr/wiring.h
	@mkdir -p $(BUILD)
	$(CC) $(CFLAGS) -o $@ $(filter %.c,$^) $(LDLIBS)
