# Top-level entry points. `make demo` and `make test` each install what they need on a fresh Debian 12 machine
# (apt packages, the Python environment, the firmware build) before doing their job.

SHELL        := /bin/bash
STAMPS       := build/stamps
VENV         := .venv
PY           := $(VENV)/bin/python
# pytest's worker processes (pytest-xdist): one per core of the 2-core machine the suite is sized for; each test
# file runs on one worker, so a module's fixtures (rendered targets, real captures read) are made once, not per worker
TEST_WORKERS ?= 2
# Debian packages, by what needs them: firmware (gcc-avr, avr-libc, binutils-avr), simulator (simavr,
# libsimavr-dev, libelf-dev, pkg-config), native tests and fuzzer (gcc, libcmocka-dev, clang,
# libclang-rt-14-dev), host (python3, python3-venv, python3-dev; libusb-1.0-0 for pyusb's camera reset), the
# relight tools the export tests run (../shared/tools/relight: Qt 6, exiv2, lcms2, libjpeg, libtiff, libpng, OpenMP),
# the browser the web console is tested in (chromium, driven by Playwright: no browser download).
APT_PACKAGES := gcc make pkg-config git gcc-avr avr-libc binutils-avr simavr libsimavr-dev libelf-dev \
                libcmocka-dev clang libclang-rt-14-dev python3 python3-venv python3-dev libusb-1.0-0 \
                libqt6core6 libqt6gui6 libexiv2-27 liblcms2-2 libjpeg62-turbo libtiff6 libpng16-16 libgomp1 \
                chromium
SUDO         := $(shell [ "$$(id -u)" = 0 ] || echo sudo)

.PHONY: bench-session
bench-session: $(STAMPS)/venv firmware sim
	$(PY) bench/session.py

.PHONY: bench-fit
bench-fit: $(STAMPS)/kernels
	$(PY) bench/fit.py --megapixels $(or $(MEGAPIXELS),10) --pool $(or $(POOL),1)

.PHONY: bench-relight
bench-relight: $(STAMPS)/kernels
	$(PY) bench/relight.py

.PHONY: bench-calibration
bench-calibration: $(STAMPS)/venv
	$(PY) bench/calibration.py

.PHONY: bench-soak
bench-soak: $(STAMPS)/venv firmware sim
	$(PY) bench/soak.py --sessions $(or $(SESSIONS),30)

.PHONY: bench-export
bench-export: $(STAMPS)/kernels
	$(PY) bench/export.py

.PHONY: bench-accuracy
bench-accuracy: $(STAMPS)/kernels
	$(PY) bench/accuracy.py $(if $(SCHEDULER),--scheduler $(SCHEDULER))

.PHONY: bench-hdr
bench-hdr: $(STAMPS)/kernels
	$(PY) bench/hdr.py

.PHONY: bench-console
bench-console: $(STAMPS)/kernels firmware sim
	$(PY) bench/console.py

.PHONY: bench-preview
bench-preview: $(STAMPS)/venv firmware sim
	$(PY) bench/preview.py

.PHONY: bench-sync
bench-sync: $(STAMPS)/venv firmware sim
	$(PY) bench/sync_latency.py

.PHONY: all setup firmware sim test test-firmware test-python fuzz demo clean help
all: firmware

help:
	@echo "make demo      run the simulated dome end to end (installs what it needs)"
	@echo "make test      every test: firmware unit tests, fuzzer (bounded), AVR build, ruff, Python tests"
	@echo "make firmware  build firmware/build/dome.elf and dome.hex (fails over the size budget)"
	@echo "make fuzz      run the firmware fuzzer for 30 minutes"
	@echo "make bench-sync  X-sync -> lamp latency of the firmware over 1024 simulated frames"
	@echo "make bench-fit  full fit of a 10 MP x 64 stack (MEGAPIXELS=n, POOL=3 for 3x3 pooling) against a numpy reference"
	@echo "make bench-relight  leave-one-out relighting (PSNR, SSIM) on the real captures and synthetic reliefs, against PTM and HSH"
	@echo "make bench-calibration  lamp-calibration accuracy on a rendered sphere capture with ground truth"
	@echo "make bench-console  the web console: verification to the page, the viewer's first image and frame rate"
	@echo "make bench-hdr      one exposure per lamp against HDR brackets by flash pulse on a relief that clips; beam falloff"
	@echo "make bench-accuracy normals on reflectance the fit does not assume (GGX, Beckmann, Ward, varnish, Oren-Nayar, plaster) x 3 shapes, every selection rule (SCHEDULER=tcp://HOST:PORT: on a Dask cluster)"
	@echo "make bench-preview live view through domed on the simulated dome: frames/s, camera setting round trip"
	@echo "make bench-export  every export format of the 10 MP bench fit (after bench-fit): seconds, peak memory"
	@echo "make bench-session  per-frame host overhead and session time against the camera-bound minimum"
	@echo "make bench-soak  SESSIONS (30) sessions through domed under kill -9, serial noise, unplugs: nothing lost or doubled"

$(STAMPS)/apt: Makefile
	@mkdir -p $(STAMPS)
	@missing=$$(for p in $(APT_PACKAGES); do dpkg-query -W -f='$${Status}\n' $$p 2>/dev/null | grep -q "ok installed" || echo $$p; done); \
	if [ -n "$$missing" ]; then \
	  echo "installing Debian packages: $$missing"; \
	  $(SUDO) apt-get update -qq && DEBIAN_FRONTEND=noninteractive $(SUDO) apt-get install -y -qq --no-install-recommends $$missing >/dev/null; \
	fi
	@touch $@

# The Python environment: Debian's python3 in a venv, exact versions from requirements.lock, the package editable.
$(STAMPS)/venv: $(STAMPS)/apt requirements.lock pyproject.toml
	@[ -x $(PY) ] || /usr/bin/python3 -m venv $(VENV)
	$(PY) -m pip install -q --disable-pip-version-check -r requirements.lock
	$(PY) -m pip install -q --disable-pip-version-check --no-deps --no-build-isolation -e .
	@touch $@

# The fit's and the renderers' kernels compiled once into numba's disk cache (host/dome/fit/__pycache__), so that
# every fit loads them: one compiled in the fitting process gives slightly different maps (docs/fitting.md).
# Again whenever the fit's code changes.
$(STAMPS)/kernels: $(STAMPS)/venv $(wildcard host/dome/fit/*.py host/dome/fit/kernels/*.py)
	$(PY) -m dome.fit.warmup
	@touch $@

setup: $(STAMPS)/venv $(STAMPS)/kernels

firmware: $(STAMPS)/apt
	$(MAKE) -C firmware avr

# domesim: the simulated dome that runs firmware/build/dome.elf (see hw-sim/README.md).
sim: $(STAMPS)/apt
	$(MAKE) -C hw-sim/harness

test-firmware: $(STAMPS)/apt
	$(MAKE) -C firmware test
	$(MAKE) -C firmware fuzz-smoke

test-python: $(STAMPS)/kernels firmware sim
	$(PY) protocol/gen.py --check
	$(PY) -m dome.events --check docs/api.md
	$(VENV)/bin/ruff check host tests bench protocol examples
	$(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadfile

test: firmware test-firmware test-python

fuzz: $(STAMPS)/apt
	$(MAKE) -C firmware fuzz

demo: $(STAMPS)/kernels firmware sim
	$(VENV)/bin/dome demo


.PHONY: console
# The simulated dome with the web console on http://127.0.0.1:8017/ (the demo's sessions), until Ctrl-C.
console: $(STAMPS)/kernels firmware sim
	$(VENV)/bin/dome demo --console

clean:
	$(MAKE) -C firmware clean
	rm -rf build
