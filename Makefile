# make run   : set up .venv and run the quick end-to-end reproduction (small sizes)
# make test  : set up .venv, then ruff and the whole pytest suite
# make bench : pytest-benchmark timing suite and reports/timing.md
# (the first target, $(STAMP), also installs the acados runtime into .venv/acados)
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# The acados runtime (solvers/acados.py), pinned by hash; pip --target keeps it out of
# site-packages, and its vendored casadi is deleted so the project's CasADi is the only one.
ACADOS_REQUIREMENTS := requirements-acados.txt
ACADOS_DIR := $(VENV)/acados

.PHONY: run test bench lint clean

$(STAMP): pyproject.toml $(ACADOS_REQUIREMENTS)
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	rm -rf $(ACADOS_DIR)
	$(BIN)/python -m pip install --quiet --no-deps --require-hashes --target $(ACADOS_DIR) -r $(ACADOS_REQUIREMENTS)
	rm -rf $(ACADOS_DIR)/casadi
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
