# Two commands for a newcomer; each creates or reuses the virtual environment in .venv.
#   make run    runs the main job on the embedded defaults (default profile)
#   make test   runs the test suite (starts its own Prefect API server)
#   make test-fast  the suite without the tests marked slow (a quick check while working)
PYTHON ?= python3
VENV   := .venv
STAMP  := $(VENV)/.installed

.PHONY: run test test-fast smoke toy env clean-state

$(STAMP): pyproject.toml
	test -x $(VENV)/bin/python || $(PYTHON) -m venv $(VENV)
	$(VENV)/bin/python -m pip install --quiet --upgrade pip
	$(VENV)/bin/python -m pip install --quiet torch==2.13.0
	$(VENV)/bin/python -m pip install --quiet -e ".[dev]"
	touch $(STAMP)

env: $(STAMP)

run: $(STAMP)
	$(VENV)/bin/ace run default

smoke: $(STAMP)
	$(VENV)/bin/ace run smoke

toy: $(STAMP)
	$(VENV)/bin/ace run toy

# Two xdist workers share the cores (tests/conftest.py gives each its share of torch's threads and a
# Prefect server of its own); PYTEST_WORKERS=0 runs the suite in this one process.
PYTEST_WORKERS ?= 2

test: $(STAMP)
	$(VENV)/bin/python -m pytest -n $(PYTEST_WORKERS) --dist worksteal $(PYTEST_ARGS)

test-fast: $(STAMP)
	$(VENV)/bin/python -m pytest -n $(PYTEST_WORKERS) --dist worksteal -m "not slow" $(PYTEST_ARGS)

clean-state:
	rm -rf .ace
