# edaq_jax developer targets.  Works on a machine with only python3.11 (or
# python3) and pip: the first target that needs it creates .venv and installs
# the project into it; it is reinstalled only when pyproject.toml changes.
# `make run` installs only what a run needs (the project's dependencies and
# the replay extra, MuJoCo); test, lint and bench add the test and
# experiments extras.

PYTHON ?= $(shell command -v python3.11 >/dev/null 2>&1 && echo python3.11 || echo python3)
VENV := .venv
VPY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
RUN_STAMP := $(VENV)/.installed-run

# Paths ruff checks (those present: git keeps no empty folders in a clean clone).
LINT_PATHS := $(wildcard edaq_jax tests experiments)

RUN_ARGS ?=
PYTEST_ARGS ?=

.PHONY: venv run test test-all test-times lint bench clean

venv: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(VPY) || $(PYTHON) -m venv $(VENV)
	$(VPY) -m pip install -e '.[test,experiments]'
	touch $(STAMP) $(RUN_STAMP)

# The project and the replay extra (MuJoCo, for the run's --replay), nothing
# of the test and experiments extras.
$(RUN_STAMP): pyproject.toml
	test -x $(VPY) || $(PYTHON) -m venv $(VENV)
	$(VPY) -m pip install -e '.[replay]'
	touch $(RUN_STAMP)

# The walking preset, then the gait played 10 steps in MuJoCo.
run: $(RUN_STAMP)
	$(VPY) -m edaq_jax.run --replay $(RUN_ARGS)

lint: venv
	$(VENV)/bin/ruff check $(LINT_PATHS)

# The fast tier for the working day: every test not marked `long` (pyproject.toml's
# markers; tests/conftest.py says how a test earns the mark).
test: venv
	$(VENV)/bin/ruff check $(LINT_PATHS)
	$(VPY) -m pytest -q -n 2 --dist loadgroup -m 'not long' $(PYTEST_ARGS)

# The whole suite, the long checks included: what CI runs (.ci/run).
test-all: venv
	$(VENV)/bin/ruff check $(LINT_PATHS)
	$(VPY) -m pytest -q -n 2 --dist loadgroup $(PYTEST_ARGS)

# The whole suite with each test's time recorded, then tests/durations.tsv (from
# which the fast tier is chosen) written again from those times.
test-times: venv
	rm -f .test-times.tsv
	EDAQ_TEST_TIMES=.test-times.tsv $(VPY) -m pytest -q -n 2 --dist loadgroup $(PYTEST_ARGS)
	$(VPY) tests/tiers.py .test-times.tsv

bench: venv
	$(VPY) -m edaq_jax.bench --quick

# Caches and build artefacts only; results under runs/ are kept.
clean:
	find . -path ./$(VENV) -prune -o -type d -name __pycache__ -prune -exec rm -rf {} +
	rm -rf .pytest_cache .ruff_cache .hypothesis build dist *.egg-info
