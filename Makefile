# The README's two commands: `make train` (install + train on the embedded default) and `make test`.
VENV ?= .venv
PY := $(VENV)/bin/python
PIP := $(VENV)/bin/pip
PYTHON ?= python3
CONFIG ?= configs/point-insertion.yaml
PYTEST_ARGS ?=

.PHONY: install train test test-unit test-quick test-integration test-system lint bench clean

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	# torch first and pinned: the CPU build on this machine's disk, never a multi-GB CUDA download.
	$(PIP) install --quiet torch==2.13.0
	$(PIP) install --quiet -e '.[dev]'
	touch $@

install: $(VENV)/.installed

train: install
	$(VENV)/bin/der run $(CONFIG)

lint: install
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

# Every group of tests (tests/unit, tests/integration, tests/system).
# The unit group is pure CPU work in one process a test, so it runs on every core (pytest-xdist);
# integration and system tests start Zenoh sessions and whole runs of their own, so they run one at a time.
# Each call fails on pytest's exit 5 (no tests collected), as on any non-zero exit.
TEST_WORKERS ?= auto
test: install lint
	$(PY) -m pytest -m unit -q -n $(TEST_WORKERS) --durations=15 $(PYTEST_ARGS)
	$(PY) -m pytest -m "integration or system" -q --durations=25 $(PYTEST_ARGS)

test-unit: install
	$(PY) -m pytest -m unit -q -n $(TEST_WORKERS) $(PYTEST_ARGS)

# The unit tests that do not train, on every core: the loop to run while editing.
test-quick: install
	$(PY) -m pytest -m "unit and not slow" -q -n $(TEST_WORKERS) $(PYTEST_ARGS)

test-integration: install
	$(PY) -m pytest -m integration -q $(PYTEST_ARGS)

test-system: install
	$(PY) -m pytest -m system -q $(PYTEST_ARGS)

bench: install
	$(PY) bench/run_all.py

clean:
	rm -rf $(VENV) runs .pytest_cache .ruff_cache
