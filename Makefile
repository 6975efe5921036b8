# Set-up on a fresh machine: `make demo` runs the main job, `make test` runs the tests.
# Each bootstraps a local virtual environment (.venv) first.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
export ROS_AUTOMATIC_DISCOVERY_RANGE ?= LOCALHOST
# Every node and command is a Python process: without bytecode each one compiles its modules again at start
# (0.5 s instead of 0.2 s a node), so the venv is installed compiled and this project's __pycache__ is kept.
unexport PYTHONDONTWRITEBYTECODE
# Solved policies and compiled kernels go to one cache whichever way a node starts (policy_tools/cache.py):
# $LANE_CHANGE_CACHE, else ~/.cache/lane_change_sim.

.PHONY: venv demo test docker-test bench tpms check-tpms clean

venv: $(STAMP)
$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	@# uv installs the same packages as pip in a third of the time; pip where uv cannot be had
	$(BIN)/pip install --quiet uv && $(BIN)/uv pip install --quiet --compile-bytecode --python $(BIN)/python \
	  -e ".[test,ros,peers]" || \
	  { $(BIN)/pip install --quiet --upgrade pip && $(BIN)/pip install --quiet -e ".[test,ros,peers]"; }
	touch $(STAMP)

demo: venv
	$(BIN)/python -m sim_bridge.demo

# Two pytest-xdist workers, a test module each at a time (the long ones first: tests/conftest.py); most tests wait
# on their runs' processes, so two at once fill the two cores (each worker's runs on ROS domains of its own)
test: venv
	$(BIN)/python -m pytest -q -n 2 --dist loadfile --no-loadscope-reorder --durations=30

# Build the pip image on a private Docker engine and run it: one run and the compose set-up, checked against
# the in-process core (docker/docker_test.sh; as root; prints a SKIP line and passes where no engine can start).
docker-test: venv
	bash docker/docker_test.sh

bench: venv
	$(BIN)/python -m benchmarks.run

# Re-derive the shipped TPMs from ../shared/data and compare (check) or rewrite them.
check-tpms: venv
	$(BIN)/policy-tools defaults
tpms: venv
	$(BIN)/policy-tools defaults --write

clean:
	rm -rf $(VENV) .pytest_cache
