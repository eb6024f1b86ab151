# Firmware build: the AVR image (build/dome.elf, build/dome.hex), native unit tests, and the fuzzer.
# Run from the repository root as `make firmware`, `make test-firmware`, `make fuzz`.

BUILD      := build
CORE_SRC   := $(wildcard core/*.c)
AVR_SRC    := $(wildcard avr/*.c)
TEST_SUPPORT := tests/fake_port.c tests/host_sim.c tests/vectors.c
TESTS      := $(patsubst tests/%.c,$(BUILD)/native/%,$(wildcard tests/test_*.c))
BUILD_ID   := $(shell git rev-parse --short=8 HEAD 2>/dev/null || echo 0)
BUILD_ID_C := $(if $(filter 0,$(BUILD_ID)),0UL,0x$(BUILD_ID)UL)

MCU        := atmega2560
F_CPU      := 16000000UL
AVR_CC     := avr-gcc
AVR_CFLAGS := -mmcu=$(MCU) -DF_CPU=$(F_CPU) -DFW_BUILD_ID=$(BUILD_ID_C) -Os -std=gnu11 -Wall -Wextra -Werror \
              -ffunction-sections -fdata-sections -Icore -Iavr
AVR_LDFLAGS := -Wl,--gc-sections
# Half of the ATmega2560's 8 KiB RAM and 256 KiB flash: the budget in docs/hardware.md.
RAM_LIMIT  := 4096
FLASH_LIMIT := 131072

CC         ?= gcc
NATIVE_CFLAGS := -std=gnu11 -g -O1 -Wall -Wextra -Werror -Icore -Itests -DPROTO_WITH_NAMES \
                 -fsanitize=address,undefined -fno-sanitize-recover=all
FUZZ_CC    := clang
FUZZ_FLAGS := -std=gnu11 -g -O1 -Icore -Itests -fsanitize=fuzzer,address,undefined -fno-sanitize-recover=all
FUZZ_SECONDS ?= 60
# make test: a fixed seed and run count, so the run is reproducible (and CI cannot fail on luck); make fuzz: random.
FUZZ_RUNS ?= 20000
FUZZ_SEED ?= 1

.PHONY: avr test fuzz-smoke fuzz clean
avr: $(BUILD)/dome.hex size-check

$(BUILD)/dome.elf: $(CORE_SRC) $(AVR_SRC) $(wildcard core/*.h avr/*.h)
	@mkdir -p $(BUILD)
	$(AVR_CC) $(AVR_CFLAGS) $(AVR_LDFLAGS) -o $@ $(CORE_SRC) $(AVR_SRC)

$(BUILD)/dome.hex: $(BUILD)/dome.elf
	avr-objcopy -O ihex -R .eeprom $< $@

.PHONY: size-check
size-check: $(BUILD)/dome.elf
	@set -e; \
	text=$$(avr-size -A $< | awk '$$1==".text"{print $$2}'); \
	data=$$(avr-size -A $< | awk '$$1==".data"{print $$2}'); \
	bss=$$(avr-size -A $< | awk '$$1==".bss"{print $$2}'); \
	flash=$$((text + data)); ram=$$((data + bss)); \
	echo "firmware size: flash $$flash / 262144 bytes ($$((flash * 100 / 262144))%), static RAM $$ram / 8192 bytes ($$((ram * 100 / 8192))%)"; \
	if [ $$ram -gt $(RAM_LIMIT) ]; then echo "FAIL: static RAM $$ram exceeds $(RAM_LIMIT) bytes (50%)"; exit 1; fi; \
	if [ $$flash -gt $(FLASH_LIMIT) ]; then echo "FAIL: flash $$flash exceeds $(FLASH_LIMIT) bytes (50%)"; exit 1; fi

$(BUILD)/native/test_%: tests/test_%.c $(CORE_SRC) $(TEST_SUPPORT) $(wildcard core/*.h tests/*.h)
	@mkdir -p $(BUILD)/native
	$(CC) $(NATIVE_CFLAGS) -o $@ $< $(CORE_SRC) $(TEST_SUPPORT) -lcmocka

test: $(TESTS)
	@set -e; for t in $(TESTS); do echo "== $$t"; VECTORS_DIR=../protocol/vectors $$t; done

$(BUILD)/fuzz/fuzz_link: fuzz/fuzz_link.c $(CORE_SRC) tests/fake_port.c $(wildcard core/*.h tests/*.h)
	@mkdir -p $(BUILD)/fuzz
	$(FUZZ_CC) $(FUZZ_FLAGS) -o $@ $< $(CORE_SRC) tests/fake_port.c

# Bounded run for `make test`: a crash, leak, hang (-timeout) or sanitizer report fails it.
fuzz-smoke: $(BUILD)/fuzz/fuzz_link
	@mkdir -p $(BUILD)/fuzz/corpus
	@echo "fuzzing the link layer, dispatcher and sequencer: $(FUZZ_RUNS) runs, seed $(FUZZ_SEED), at most $(FUZZ_SECONDS) s (log: $(BUILD)/fuzz/fuzz.log)"
	@if $< -seed=$(FUZZ_SEED) -runs=$(FUZZ_RUNS) -max_total_time=$(FUZZ_SECONDS) -timeout=5 -rss_limit_mb=1024 -print_final_stats=1 \
	     -artifact_prefix=$(BUILD)/fuzz/ $(BUILD)/fuzz/corpus fuzz/seeds > $(BUILD)/fuzz/fuzz.log 2>&1; then \
	  grep -E "^Done|stat::(number_of_executed_units|peak_rss_mb)|cov:" $(BUILD)/fuzz/fuzz.log | tail -4; \
	else \
	  tail -60 $(BUILD)/fuzz/fuzz.log; echo "FUZZER FOUND A PROBLEM: reproducer in $(BUILD)/fuzz/"; exit 1; \
	fi

fuzz: FUZZ_SECONDS := 1800
fuzz: FUZZ_RUNS := -1
fuzz: FUZZ_SEED := 0
fuzz: fuzz-smoke

clean:
	rm -rf $(BUILD)
