# Set-up on a fresh machine: `make demo` runs the main job, `make test` runs the tests.
# Each bootstraps a local virtual environment (.venv) first.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
export ROS_AUTOMATIC_DISCOVERY_RANGE ?= LOCALHOST
export NUMBA_CACHE_DIR ?= $(CURDIR)/.cache/numba
# solved default policies are cached here (policy_tools.defaults)
export LANE_CHANGE_CACHE ?= $(CURDIR)/.cache/policies

.PHONY: venv demo test docker-test bench tpms check-tpms clean

venv: $(STAMP)
$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e ".[test,ros]"
	touch $(STAMP)

demo: venv
	$(BIN)/python -m sim_bridge.demo

test: venv
	$(BIN)/python -m pytest -q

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
	rm -rf $(VENV) .cache .pytest_cache
