# make run   : set up .venv and run the quick end-to-end reproduction (small sizes)
# make test  : set up .venv, then ruff and the whole pytest suite
# make bench : pytest-benchmark timing suite and reports/timing.md
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: run test bench lint clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

run: $(STAMP)
	$(BIN)/harness reproduce --profile quick --out reports/reproduce --readme README.md

lint: $(STAMP)
	$(BIN)/ruff check .

test: lint
	$(BIN)/pytest

bench: $(STAMP)
	$(BIN)/harness bench --report

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
