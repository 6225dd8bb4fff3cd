# Two commands for a fresh machine: `make demo` (main job) and `make test` (the test suite); `make docs` builds the site.
# Each creates .venv if missing and installs, with constraints.txt (the exact versions of the last green CI run),
# torch 2.13.0 (CPU) first and then the project with its extras.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.aiflow-installed
EXTRAS := dev,bench,docs,view,cluster
LATEST := .venv-latest
export WARP_CACHE_PATH ?= $(CURDIR)/.warp_cache
export MPLBACKEND ?= Agg
# test processes (pytest-xdist): whole files per worker, so a file's fixtures and Warp modules are built once;
# Warp's kernel cache is shared between the workers (tests/conftest.py: one worker builds a module, the other waits);
# the files keep the collection order, in which tests/conftest.py puts the longest first
WORKERS ?= 2
PARALLEL := -n $(WORKERS) --dist loadfile --no-loadscope-reorder
comma := ,

.PHONY: demo test test-fast test-latest constraints bench lint install docs browser

$(STAMP): pyproject.toml constraints.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -c constraints.txt torch==2.13.0
	$(PY) -m pip install -q -c constraints.txt -e '.[$(EXTRAS)]'
	touch $(STAMP)

install: $(STAMP)

# the flagship: planner + multi-modal MPPI push or pull a box to its goal pose in both configurations (2 trials, < 1 min)
demo: $(STAMP)
	$(VENV)/bin/aiflow run push-pull skills=multimodal samples_per_mode=100 max_time_s=20 --trials 2 --out runs/push-pull
	@echo "GIF: runs/push-pull/push_pull_corner-corner_multimodal.gif"

# the browser test of `aiflow view` drives Debian's chromium with playwright; where it cannot be installed (no apt,
# no root) that test is skipped and says so
browser:
	@command -v chromium >/dev/null || command -v chromium-browser >/dev/null || \
		( (apt-get update -qq && apt-get install -y -qq chromium chromium-driver) >/dev/null 2>&1 || \
		  (sudo -n apt-get update -qq && sudo -n apt-get install -y -qq chromium chromium-driver) >/dev/null 2>&1 || \
		  echo "make test: could not install chromium; the browser test of aiflow view will be skipped" )

# the suite as CI runs it; its 15 slowest tests are listed at the end, so a test that grows is seen at once
test: $(STAMP) browser
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(PY) -m pytest -q $(PARALLEL) --durations=15

# the edit loop: the suite without the tests marked slow (each behaviour still has its fast test), under 2 minutes
test-fast: $(STAMP)
	$(PY) -m pytest -q $(PARALLEL) -m "not slow"

# the whole suite on the newest release of every dependency, without constraints.txt and without the upper bounds of
# pyproject.toml (the project is installed without its requirements, then their bare names); torch stays 2.13.0, as
# a bare torch is a multi-gigabyte CUDA build. Not part of .ci/run: it finds the next engine break before users do.
test-latest: browser
	test -x $(LATEST)/bin/python || $(PYTHON) -m venv $(LATEST)
	$(LATEST)/bin/python -m pip install -q --upgrade pip
	$(LATEST)/bin/python -m pip install -q torch==2.13.0
	$(LATEST)/bin/python -m pip install -q --no-deps -e .
	echo "torch==2.13.0" > $(LATEST)/torch-constraint.txt
	$(LATEST)/bin/python -m pip install -q --upgrade --upgrade-strategy eager -c $(LATEST)/torch-constraint.txt \
		$$($(LATEST)/bin/python .ci/requirement_names.py $(subst $(comma), ,$(EXTRAS)))
	$(LATEST)/bin/python -m pip list --format=freeze | grep -iE '^(torch|warp-lang|newton|mujoco)=='
	WARP_CACHE_PATH=$(CURDIR)/.warp_cache-latest $(LATEST)/bin/python -m pytest -q $(PARALLEL)

# after a green run: write the exact versions of .venv into constraints.txt (torch without its +cpu local tag)
constraints: $(STAMP)
	( sed -n '1,2p' constraints.txt; $(PY) -m pip freeze --exclude-editable | sed -E 's/^torch==([^+]*)\+.*$$/torch==\1/' ) \
		> constraints.txt.new && mv constraints.txt.new constraints.txt

bench: $(STAMP)
	for script in discrete_vs_pymdp continuous_control physics_rollout mppi_rate m3p2i_rate mppi_iteration newton_rate; do \
		PYTHONPATH=. $(PY) benchmarks/$$script.py || exit 1; done
	PYTHONPATH=. $(PY) benchmarks/mppi_vs_pytorch_mppi.py --quick
	PYTHONPATH=. $(PY) benchmarks/mujoco_anchor.py --quick

# the documentation site, notebooks executed, warnings as errors: open docs/_build/html/index.html
docs: $(STAMP)
	AIFLOW_DOCS_EXECUTE=force $(PY) -m sphinx -W --keep-going -E -b html docs docs/_build/html
	@echo "site: docs/_build/html/index.html"

lint: $(STAMP)
	$(VENV)/bin/ruff check .
