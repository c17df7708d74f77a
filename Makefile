# One-command set-up: `make run` (the main job) and `make test` install everything first.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
PIP    := $(PY) -m pip
STAMP  := $(VENV)/.installed

.PHONY: install run test test-slow lint format clean

install: $(STAMP)

# torch is pinned (constraints.txt) to the CPU build so no multi-GB CUDA wheel is pulled.
$(STAMP): pyproject.toml constraints.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PIP) install --quiet --upgrade pip
	$(PIP) install --quiet -c constraints.txt torch==2.13.0
	$(PIP) install --quiet -c constraints.txt -e ".[test]"
	touch $(STAMP)

# The main job: GPREPS on ball throwing (40 real episodes), a progress bar and a final accuracy line.
run: install
	$(VENV)/bin/gpreps-train task=throwing $(ARGS)

test: install
	$(PY) -m pytest -q $(PYTEST_ARGS)

test-slow: install
	$(PY) -m pytest -q -m slow $(PYTEST_ARGS)

lint: install
	$(VENV)/bin/ruff check gpreps tests experiments
	$(VENV)/bin/ruff format --check gpreps tests experiments

format: install
	$(VENV)/bin/ruff format gpreps tests experiments
	$(VENV)/bin/ruff check --fix gpreps tests experiments

clean:
	rm -rf $(VENV) outputs multirun .pytest_cache
