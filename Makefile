# Two set-up commands: `make demo` and `make test`. Both build .venv from scratch, system libraries included.
PY      ?= python3
VENV    := .venv
VPY     := $(VENV)/bin/python
STAMP   := $(VENV)/.installed

.PHONY: demo test bench fuzz streams system clean

# open3d links libusb-1.0 at import time; hidapi's wheel bundles its own hidraw backend.
# chromium (headless) opens the preview's web viewer in the tests, as a person's browser would.
system:
	@if ! ldconfig -p | grep -q 'libusb-1.0.so.0'; then \
		if [ "$$(id -u)" = 0 ]; then apt-get update -qq && apt-get install -y -qq libusb-1.0-0; \
		else sudo apt-get update -qq && sudo apt-get install -y -qq libusb-1.0-0; fi; fi
	@if ! command -v chromium >/dev/null; then \
		if [ "$$(id -u)" = 0 ]; then apt-get update -qq && apt-get install -y -qq chromium; \
		else sudo apt-get update -qq && sudo apt-get install -y -qq chromium; fi; fi

$(STAMP): pyproject.toml | system
	$(PY) -m venv $(VENV)
	$(VPY) -m pip install -q --upgrade pip
	# torch first, pinned, so that nothing later resolves a CUDA build
	$(VPY) -m pip install -q torch==2.13.0
	$(VPY) -m pip install -q -e '.[test]'
	touch $(STAMP)

demo: system $(STAMP)
	$(VPY) cli.py demo

test: system $(STAMP)
	$(VPY) -m pytest

bench: system $(STAMP)
	$(VPY) -m pip install -q -e '.[bench]'
	$(VPY) benchmarks/decode.py
	$(VPY) benchmarks/body.py
	$(VPY) benchmarks/formats.py
	$(VPY) benchmarks/fusion.py
	$(VPY) benchmarks/sync.py
	$(VPY) benchmarks/features.py
	$(VPY) benchmarks/train.py
	$(VPY) benchmarks/train.py --preset compact
	$(VPY) benchmarks/synth.py
	$(VPY) benchmarks/preview.py
	$(VPY) benchmarks/batch.py
	$(VPY) benchmarks/record.py --duration 30

# Regenerates the shipped recorded streams in data/streams from the project's own simulated body motion.
streams: system $(STAMP)
	$(VPY) -m sim.streams data/streams

fuzz: system $(STAMP)
	$(VPY) -m pip install -q -e '.[fuzz]'
	$(VPY) tests/fuzz_atheris.py -atheris_runs=200000

clean:
	rm -rf $(VENV) .pytest_cache .hypothesis
