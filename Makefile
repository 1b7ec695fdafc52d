# nscbf: `make run` and `make test` set everything up from nothing (a Python venv with pinned packages,
# the native module built in release mode) and then do their job.
SHELL := /bin/bash
VENV := .venv
PY := $(VENV)/bin/python
export VIRTUAL_ENV := $(abspath $(VENV))
export PATH := $(abspath $(VENV))/bin:$(PATH)
OUT ?= recordings
SCENARIO ?= scenarios/join_boxes.toml

.PHONY: setup build run test test-rs test-py check bench clean

setup: build

$(VENV)/.deps: requirements.txt
	python3 -m venv $(VENV)
	$(PY) -m pip install --quiet --disable-pip-version-check -r requirements.txt
	touch $@

# Rebuilt whenever any Rust source changed (cargo decides what is stale).
build: $(VENV)/.deps
	$(VENV)/bin/maturin develop --release --locked --quiet

run: setup
	$(VENV)/bin/nscbf run $(SCENARIO) --out $(OUT)

# `check` runs every shipped scenario against its expectations and baselines (the regression gate).
test: setup test-rs test-py check

test-rs:
	cargo test --workspace --release --locked

test-py: setup
	$(PY) -m pytest -q

check: setup
	$(VENV)/bin/nscbf check --quiet

bench: setup
	cargo bench --workspace
	$(PY) -m nscbf.bench

clean:
	rm -rf $(VENV) target recordings
