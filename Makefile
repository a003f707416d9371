# Quick start:  make demo   (set up, then dvc repro: record the default logs, run every stage, write the reports)
#               make test   (set up, run the whole test suite, rendering tests included)
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# the tests run on every core (pytest-xdist), a module's tests on one worker so that its fixtures are
# made once; PYTEST_JOBS= runs them in this process
PYTEST_JOBS ?= -n auto --dist loadfile
# pytest keeps its rewritten test modules as bytecode; an environment that turns bytecode off makes
# every worker rewrite and compile them all again (7 s of each worker's 15 s collection)
PYTEST := PYTHONDONTWRITEBYTECODE= $(BIN)/pytest

.PHONY: demo test test-quick fuzz setup bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test,workflow]'
	touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	PATH="$(abspath $(BIN)):$$PATH" $(BIN)/dvc repro
	$(BIN)/dvc metrics show
	@echo "demo: logs in datasets/logs/ (they open in Foxglove), self-observations in datasets/extracted/, body schemas in datasets/models/*/schema.json, detections, metrics and the HTML report in reports/<scenario>/ (report.html); dvc plots show draws the curves"

test: $(STAMP)
	$(BIN)/ruff check pipeline recorder tests benchmarks
	$(BIN)/mypy
	.ci/install-browser
	.ci/install-foxglove-check
	$(PYTEST) -q $(PYTEST_JOBS)

# not the rendering, slow, fuzz or browser tests
test-quick: $(STAMP)
	$(PYTEST) -q $(PYTEST_JOBS) -m "not sim and not slow and not fuzz and not browser"

# the long fuzz run (10,000 damaged logs and 2,000 damaged bags through extract, inspect --strict and detect;
# its figures go to the results page, docs/results.md)
fuzz: $(STAMP)
	$(BIN)/python -m tests.pipeline.io.fuzz --mutants 10000 --bag-mutants 2000 --json docs/results/fuzz.json
	$(BIN)/python benchmarks/make_results_page.py

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_recorder.py
	$(BIN)/python benchmarks/bench_extract.py

# docs: regenerate the generated pages (file contracts, CLI reference, results page from docs/results/*.json)
# and the transcripts of README.md and docs/tutorial.md from a real run of their commands (about 6 minutes)
.PHONY: docs
docs: $(STAMP)
	$(BIN)/python -c "from pipeline.io.contracts import contracts_markdown; print(contracts_markdown(), end='')" > docs/reference/contracts.md.tmp
	mv docs/reference/contracts.md.tmp docs/reference/contracts.md
	$(BIN)/python docs/make_cli_reference.py
	$(BIN)/python benchmarks/make_results_page.py
	$(BIN)/python docs/make_transcripts.py

clean:
	rm -rf $(VENV) .pytest_cache
