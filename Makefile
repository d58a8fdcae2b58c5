# Two commands do all set-up on a fresh machine (see README):
#   make run    install into .venv if needed, then train on configs/local.yaml
#   make test   install into .venv if needed, then run the test suite
PYTHON ?= python3
VENV ?= .venv
CONFIG ?= configs/local.yaml
# pytest-xdist workers for `make test` (2: the 2-core machines the suite's budget is for;
# TEST_WORKERS=0 runs it in this process). tests/conftest.py keeps the Ray tests on one worker.
TEST_WORKERS ?= 2
# hanabi-learning-environment 0.0.4 builds with CMake; CMake 4 refuses its
# old cmake_minimum_required without this.
export CMAKE_POLICY_VERSION_MINIMUM := 3.5

.PHONY: install run test test-all

# The C backend of the Hanabi env is compiled by the install: its sources count too.
$(VENV)/.installed: pyproject.toml constraints.txt setup.py envs/_hanabi_c_build.py envs/hanabi_step.c
	$(PYTHON) -m venv $(VENV)
	$(VENV)/bin/pip install -c constraints.txt -e ".[dev]"
	touch $@

install: $(VENV)/.installed

run: install
	$(VENV)/bin/python launch/hanabi_pool.py --config $(CONFIG)

test: install
	$(VENV)/bin/python -m pytest -n $(TEST_WORKERS)

# The slow learning tests too (not part of CI's budget).
test-all: install
	$(VENV)/bin/python -m pytest -n $(TEST_WORKERS) -m ""
