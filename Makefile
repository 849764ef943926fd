# bandprec: set-up, tests, demo and benchmarks. Every target works from a fresh clone.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
PLUGINS := $(wildcard plugins/*/pyproject.toml)

.PHONY: all install test demo bench results clean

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

# docs/results.md from the trained runs (see docs/catching.md for how each run is trained); ≈ 40 min.
SHIPPED := runs/catching_margin
results: $(STAMP)
	$(BIN)/python benchmarks/catching_results.py $(SHIPPED) --grid 10 10 5 10 5 2 \
		--compare "c_v 0.45=runs/catching_cv045" \
		--compare "boxes only (sample_margin 0)=runs/catching_v3" \
		--compare "no mount-clearance term, boxes only=runs/catching_v2" \
		--compare "ablation: t_catch = t_base (diverged at step 6122; checkpoint of step 6100)=runs/catching_fixed_catch_time_lr" \
		--compare "ablation: start configuration fixed=runs/catching_fixed_start" \
		--compare "the paper's schedule with λ = 3 (stalled)=runs/catching_paper_schedule"
	$(BIN)/python benchmarks/catching_simulation.py \
		--model "ours: c_v 0.3, boxes +10 % (shipped)=$(SHIPPED)" \
		--model "c_v 0.45, boxes +10 %=runs/catching_cv045" \
		--model "ours on the boxes only (sample_margin 0, the earlier model)=runs/catching_v3" \
		--model "the paper's schedule with λ = 3 (stalled, stopped at step 2330)=runs/catching_paper_schedule" \
		--throws 1000 --grid-states 500 --sweep-throws 300 --sweep-models 2 --workers 2
	$(BIN)/python benchmarks/catching_simulation.py --section simulation-ablations --rates-only \
		--model "ablation: t_catch = t_base (diverged at step 6122; checkpoint of step 6100)=runs/catching_fixed_catch_time_lr" \
		--model "ablation: start configuration fixed=runs/catching_fixed_start" \
		--throws 1000 --grid-states 500 --workers 2

clean:
	rm -rf $(VENV) .pytest_cache .hypothesis
