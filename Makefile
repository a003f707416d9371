# Quick start:  make demo   (set up, record the default log, run what exists of the pipeline)
#               make test   (set up, run the whole test suite, rendering tests included)
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test test-quick setup bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test,workflow]'
	touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	$(BIN)/recorder record --arm sturm6 --scenario blocked-joint --steps 400 --seed 0 --force -o datasets/logs/blocked.mcap
	$(BIN)/pipeline inspect datasets/logs/blocked.mcap
	$(BIN)/pipeline extract datasets/logs/blocked.mcap -o datasets/extracted/blocked
	$(BIN)/pipeline fit datasets/extracted/blocked -o datasets/models/blocked --first 100 --theta auto
	$(BIN)/pipeline select datasets/models/blocked
	$(BIN)/pipeline detect datasets/logs/blocked.mcap --theta auto --trim 0.2
	@echo "demo: log datasets/logs/blocked.mcap (opens in Foxglove); self-observations in datasets/extracted/blocked/; body schema learned from the healthy first 100 steps in datasets/models/blocked/schema.json; detections in reports/blocked/events.json"

test: $(STAMP)
	$(BIN)/ruff check pipeline recorder tests benchmarks
	.ci/install-browser
	$(BIN)/pytest -q

test-quick: $(STAMP)
	$(BIN)/pytest -q -m "not sim and not slow"

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_recorder.py
	$(BIN)/python benchmarks/bench_extract.py

clean:
	rm -rf $(VENV) .pytest_cache
