# bandprec: set-up, tests, demo and benchmarks. Every target works from a fresh clone.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
PLUGINS := $(wildcard plugins/*/pyproject.toml)

.PHONY: all install test demo bench clean

all: test

# torch==2.13.0 first: the CPU build that lies on this machine (an unpinned torch pulls a CUDA build).
$(STAMP): pyproject.toml $(PLUGINS)
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet torch==2.13.0
	$(BIN)/python -m pip install --quiet -e '.[dev]' $(foreach p,$(PLUGINS),-e $(dir $(p))) -e 'plugins/catching[sim]'
	touch $(STAMP)

install: $(STAMP)

test: $(STAMP)
	$(BIN)/python -m pytest -q tests $(wildcard plugins/*/tests)

# The main job: plan catches for 1000 sample throws with the shipped catching model.
demo: $(STAMP)
	$(BIN)/python -m bandprec_catching.demo

bench: $(STAMP)
	$(BIN)/python benchmarks/layer_speed.py

clean:
	rm -rf $(VENV) .pytest_cache .hypothesis
