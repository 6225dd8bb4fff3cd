# Two commands for a fresh machine: `make demo` (main job) and `make test` (the test suite); `make docs` builds the site.
# Each creates .venv if missing, installs torch 2.13.0 (CPU) first and then the project with its extras.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.aiflow-installed
export WARP_CACHE_PATH ?= $(CURDIR)/.warp_cache
export MPLBACKEND ?= Agg

.PHONY: demo test bench lint install docs browser

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[dev,bench,docs,view]'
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

test: $(STAMP) browser
	$(VENV)/bin/ruff check .
	$(PY) -m pytest -q

bench: $(STAMP)
	for script in discrete_vs_pymdp continuous_control physics_rollout mppi_rate m3p2i_rate newton_rate; do \
		PYTHONPATH=. $(PY) benchmarks/$$script.py || exit 1; done
	PYTHONPATH=. $(PY) benchmarks/mppi_vs_pytorch_mppi.py --quick
	PYTHONPATH=. $(PY) benchmarks/mujoco_anchor.py --quick

# the documentation site, notebooks executed, warnings as errors: open docs/_build/html/index.html
docs: $(STAMP)
	AIFLOW_DOCS_EXECUTE=force $(PY) -m sphinx -W --keep-going -E -b html docs docs/_build/html
	@echo "site: docs/_build/html/index.html"

lint: $(STAMP)
	$(VENV)/bin/ruff check .
