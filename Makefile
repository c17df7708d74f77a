# One-command set-up: `make run` (the main job) and `make test` install everything first.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
PIP    := $(PY) -m pip
STAMP  := $(VENV)/.installed
TORCH_STAMP := $(VENV)/.torch
# TORCH_INDEX: a wheel index for the torch step alone, e.g. the CPU-only one docker/Dockerfile uses:
#   make install TORCH_INDEX=https://download.pytorch.org/whl/cpu
# Empty (the default): torch comes from pip's usual indexes, as before. Set: it is that step's
# --index-url (not --extra-index-url, which would keep PyPI's CUDA build a candidate); torch's own
# dependencies come from that index too (it carries them), gpreps' from the usual ones in the next
# step. constraints.txt's torch==2.13.0 admits 2.13.0+cpu (PEP 440 ignores a candidate's local
# label against a public version). A finished .venv is not redone for a new TORCH_INDEX alone:
# `make clean install TORCH_INDEX=...`.
TORCH_INDEX ?=
TORCH_INDEX_OPT = $(if $(strip $(TORCH_INDEX)), --index-url $(strip $(TORCH_INDEX)))

.PHONY: install torch run test test-slow lint format clean

install: $(STAMP)

# `make torch`: the .venv with pip and torch alone (docker/Dockerfile's dependency layer, which
# a code edit does not rebuild); `make install` runs it first. constraints.txt pins torch's
# version (2.13.0; on the dev/CI machines a local CPU wheel) and pip's; on another machine the
# same torch from PyPI may be a CUDA build: TORCH_INDEX (above) picks the CPU one.
torch: $(TORCH_STAMP)

$(TORCH_STAMP): constraints.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PIP) install --quiet -c constraints.txt --upgrade pip
	$(PIP) install --quiet$(TORCH_INDEX_OPT) -c constraints.txt torch==2.13.0
	touch $(TORCH_STAMP)

$(STAMP): $(TORCH_STAMP) pyproject.toml constraints.txt
	$(PIP) install --quiet -c constraints.txt -e ".[test]"
	touch $(STAMP)

# The main job: GPREPS on ball throwing (40 real episodes) with the settings measured best
# (experiment=throwing_more_pseudo_inputs; the paper's own: gpreps-train task=throwing), a progress bar
# and a final accuracy line.
run: install
	$(VENV)/bin/gpreps-train experiment=throwing_more_pseudo_inputs $(ARGS)

# The default suite on every core (pytest-xdist; an idle worker takes tests queued for a busy one;
# PYTEST_WORKERS=0 runs it in this process alone, e.g. under a debugger); the slow tests one at
# a time (their fault injection kills processes).
PYTEST_WORKERS ?= auto

test: install
	$(PY) -m pytest -q -n $(PYTEST_WORKERS) --dist worksteal $(PYTEST_ARGS)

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
