# Two commands for a fresh machine: `make demo` (main job) and `make test` (the test suite).
# Each creates .venv if missing, installs torch 2.13.0 (CPU) first and then the project with its extras.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.aiflow-installed
export WARP_CACHE_PATH ?= $(CURDIR)/.warp_cache
export MPLBACKEND ?= Agg

.PHONY: demo test bench lint install

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[dev,bench]'
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/aiflow run omni-push --out runs/omni-push

test: $(STAMP)
	$(VENV)/bin/ruff check .
	$(PY) -m pytest -q

bench: $(STAMP)
	$(PY) benchmarks/discrete_vs_pymdp.py

lint: $(STAMP)
	$(VENV)/bin/ruff check .
