# Two entry points: `make demo` runs the paper's experiment in simulation, `make test` runs every check.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test bench lint browser clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e ".[dev]"
	$(BIN)/python -m tandem.bench.warm
	touch $(STAMP)

demo: $(STAMP)
	rm -rf runs/paper
	$(BIN)/tandem experiment --paper --out runs/paper

lint: $(STAMP)
	$(BIN)/ruff check src tests scripts examples
	$(BIN)/ruff format --check src tests scripts examples
	$(BIN)/mypy

browser:
	@bash scripts/ensure_chromium.sh

test: lint browser
	$(BIN)/python -m pytest; rc=$$?; if [ $$rc -eq 5 ]; then echo "no tests selected"; exit 0; fi; exit $$rc

bench: $(STAMP)
	$(BIN)/tandem bench

clean:
	rm -rf $(VENV) runs .pytest_cache .mypy_cache .ruff_cache
