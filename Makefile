# The README's two commands: `make train` (install + train on the embedded default) and `make test`.
VENV ?= .venv
PY := $(VENV)/bin/python
PIP := $(VENV)/bin/pip
PYTHON ?= python3
CONFIG ?= configs/point-insertion.yaml
PYTEST_ARGS ?=

.PHONY: install train test test-unit test-quick test-integration test-system test-multihost test-container lint bench clean

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	# torch first and pinned: the CPU build on this machine's disk, never a multi-GB CUDA download.
	# pip byte-compiles what it installs (torch alone: 37 of its 50 s). Keep it: with PYTHONDONTWRITEBYTECODE
	# set (as on this machine kind) Python never writes a .pyc, and every process would compile torch anew.
	$(PIP) install --quiet torch==2.13.0
	$(PIP) install --quiet -e '.[dev]'
	touch $@

install: $(VENV)/.installed

train: install
	$(VENV)/bin/der run $(CONFIG)

lint: install
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

# Every group of tests (tests/unit, tests/integration, tests/system, tests/multihost), two groups at once:
# integration, system and multihost tests start Zenoh sessions and whole runs of their own (the multihost
# ones across network namespaces, as root: scripts/multihost_deps.sh installs ip and iptables if missing),
# so they run one at a time,
# and the unit group (pure CPU work, on every core with pytest-xdist) runs beside them at the lowest CPU
# priority, on the CPU their runs leave idle (scripts/run_tests.py; TEST_SERIAL=1: one group after the other).
# Fails on pytest's exit 5 (no tests collected), as on any non-zero exit.
TEST_WORKERS ?= auto
TEST_SERIAL ?=
test: install lint
	scripts/multihost_deps.sh
	$(PY) scripts/run_tests.py --workers $(TEST_WORKERS) $(if $(TEST_SERIAL),--serial) -- $(PYTEST_ARGS)

test-unit: install
	$(PY) -m pytest -m unit -q -n $(TEST_WORKERS) $(PYTEST_ARGS)

# The unit tests that do not train, on every core: the loop to run while editing.
test-quick: install
	$(PY) -m pytest -m "unit and not slow" -q -n $(TEST_WORKERS) $(PYTEST_ARGS)

test-integration: install
	$(PY) -m pytest -m integration -q $(PYTEST_ARGS)

test-system: install
	$(PY) -m pytest -m system -q $(PYTEST_ARGS)

# Services on separate hosts: network namespaces on a bridge, with partitions and stopped shards (root).
# Required here: where namespaces cannot be made, the group fails instead of skipping.
test-multihost: install
	scripts/multihost_deps.sh
	DER_REQUIRE_MULTIHOST=1 $(PY) -m pytest -m multihost -q $(PYTEST_ARGS)

# compose.yaml run by Docker, offline (root): installs docker.io, docker-compose and debootstrap with apt
# where they are missing, starts dockerd when none answers, builds a Debian base image, a wheelhouse and
# der's image, then `docker compose up --scale actor=2` trains (tests/container/). Not in `make test`.
test-container: install
	DER_REQUIRE_CONTAINER=1 $(PY) -m pytest -m container -q $(PYTEST_ARGS)

# The benchmarks' baselines (cpprb, Stable-Baselines3, MuJoCo) are their own extra: tests do not need them.
bench: install
	$(PIP) install --quiet -e '.[dev,bench]'
	$(PY) bench/run_all.py

clean:
	rm -rf $(VENV) runs .pytest_cache .ruff_cache
