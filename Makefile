# bandprec: set-up, tests, demo and benchmarks. Every target works from a fresh clone.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
PIP := $(BIN)/python -m pip
STAMP := $(VENV)/.installed
DEMO_STAMP := $(VENV)/.demo-installed
PLUGINS := $(wildcard plugins/*/pyproject.toml)
SOURCES := pyproject.toml setup.py tools/build_backend.py $(wildcard src/bandprec/_native/csrc/*) $(PLUGINS)
# torch==2.13.0: the CPU build that lies on this machine (an unpinned torch pulls a CUDA build; elsewhere
# pip install torch --index-url https://download.pytorch.org/whl/cpu, README "Install").
TORCH := torch==2.13.0
SHELL := /bin/bash
.SHELLFLAGS := -o pipefail -ec
# pip's build output only shows with -v: keep its steps and bandprec's own build lines (the kernels), log the rest
SHOWN = 2>&1 | tee -a $(VENV)/install.log | grep --line-buffered -E '^(Collecting|Obtaining|Installing|Successfully)|bandprec:|ERROR|rror:'

.PHONY: all install test fuzz demo wheels wheels-smoke bench bench-suite bench-step-control bench-crocoddyl results clean

all: test

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(PIP) install --upgrade pip

# What the demo needs, and only that: torch, the core (pin, and the kernels compiled against it: setup.py, a C++17
# compiler) and the catching plugin with MuJoCo. The build's requirements go into .venv with pin (no isolated build
# environment installing libpinocchio a second time). Each step says what it does; pip's full output: .venv/install.log.
BUILD_REQUIRES := 'pin>=4.0,<5' pybind11 'setuptools>=68' wheel 'cmeel-eigen>=3.4'
$(DEMO_STAMP): $(SOURCES) | $(BIN)/python
	@echo "== [1/2] $(TORCH) (the CPU build), pin and the kernels' build requirements"
	$(PIP) install --progress-bar on $(TORCH) $(BUILD_REQUIRES)
	@echo "== [2/2] bandprec (compiling its kernels: about 2 min) and the catching plugin with MuJoCo"
	$(PIP) install -v --no-build-isolation -e . -e 'plugins/catching[sim]' $(SHOWN)
	touch $@

# The rest for the tests: the reaching plugin, Drake, meshcat and the dev tools (the kernels' build is reused).
$(STAMP): $(DEMO_STAMP)
	@echo "== the reaching plugin, Drake, meshcat, pytest, hypothesis and ruff"
	$(PIP) install -v --no-build-isolation -e '.[dev,viz]' $(foreach p,$(PLUGINS),-e $(dir $(p))) \
		-e 'plugins/catching[sim,drake]' $(SHOWN)
	touch $@

install: $(STAMP)

# Every test; the fault-injection suites (tests/test_fuzz_*.py) with a few examples (hypothesis profile ci, ≈ 35 s).
test: $(STAMP)
	$(BIN)/python -m ruff check .
	HYPOTHESIS_PROFILE=ci $(BIN)/python -m pytest -q

# The fault-injection suites with ten times as many examples (profile fuzz, tests/conftest.py); ≈ 6 min on 2 cores.
FUZZ := tests/test_fuzz_resume.py tests/test_fuzz_files.py tests/test_fuzz_values.py
fuzz: $(STAMP)
	HYPOTHESIS_PROFILE=fuzz $(BIN)/python -m pytest -q $(FUZZ)

# The main job: plan catches for 1000 sample throws with the shipped catching model.
demo: $(DEMO_STAMP)
	$(BIN)/python -m bandprec_catching.demo

# Wheels of the core and both plugins (dist/), installed into a fresh environment from them alone (the core's
# extras pull the plugins), and a smoke test there: the tasks, the compiled kernels in use, a catch, a training.
SMOKE := .venv-smoke
wheels: $(STAMP)
	rm -rf dist
	$(PIP) wheel --no-deps -w dist . plugins/reaching plugins/catching plugins/via_point
wheels-smoke: wheels
	rm -rf $(SMOKE) && $(PYTHON) -m venv $(SMOKE)
	$(SMOKE)/bin/python -m pip install --upgrade pip $(TORCH)
	$(SMOKE)/bin/python -m pip install --find-links dist 'bandprec[reaching,sim]==0.1.0'
	cd $(SMOKE) && bin/bandprec --version && bin/bandprec tasks
	cd $(SMOKE) && bin/bandprec info | tee info.txt && grep -q '^kernels    compiled' info.txt
	cd $(SMOKE) && bin/bandprec catch --position 4.2 0.3 -0.855 --velocity -3.2 0 5.81
	cd $(SMOKE) && bin/bandprec train reaching --steps 20 --out run --quiet && test -s run/model.pt

bench: $(STAMP)
	$(BIN)/python benchmarks/layer_speed.py
	$(BIN)/python benchmarks/task_speed.py

# Across robots, tasks and methods (docs/benchmarks.md, "Across robots, tasks and methods"): per-instance solves,
# limits as penalties or constraints in a solve and in training (3 seeds); ≈ 40 min on 2 cores.
bench-suite: $(STAMP)
	$(BIN)/python benchmarks/suite.py
	$(BIN)/python benchmarks/limits_solve.py
	$(BIN)/python benchmarks/limits_training.py

# The step control on untuned per-instance problems (robots × lengths × task weights × learning rates); ≈ 30 min.
bench-step-control: $(STAMP)
	$(BIN)/python benchmarks/step_control.py --out docs/benchmarks.md

# Per-instance solve time beside crocoddyl's FDDP on the same reach problem. crocoddyl needs pin 4.0.0
# (with 4.1 its dynamics silently lose gravity), so it gets an environment of its own.
CROC := .venv-crocoddyl
$(CROC)/.installed:
	test -x $(CROC)/bin/python || $(PYTHON) -m venv $(CROC)
	$(CROC)/bin/python -m pip install --quiet "pin==4.0.0" crocoddyl example-robot-data
	touch $@

bench-crocoddyl: $(STAMP) $(CROC)/.installed
	$(BIN)/python benchmarks/solve_speed.py
	$(CROC)/bin/python benchmarks/crocoddyl_reach.py

# docs/results.md from the trained runs (docs/catching.md lists how each is trained); ≈ 2 h.
# The timing (the last script) wants an idle machine.
SHIPPED := runs/catching
# the model shipped before the step control, from the repository's history
PREVIOUS := runs/previous_shipped.pt
$(PREVIOUS):
	mkdir -p runs
	git show 2c545ae:plugins/catching/src/bandprec_catching/model/catcher.pt > $@

results: $(STAMP) $(PREVIOUS)
	$(BIN)/python benchmarks/catching_results.py $(SHIPPED) --grid 10 10 5 10 5 2 \
		--compare "the paper's recipe as written (Sec. 5.4), start learned=runs/catching_paper" \
		--compare "the paper's recipe, start fixed=runs/catching_paper_fixed_start" \
		--compare "our recipe, start learned (the paper's model)=runs/catching_learned_start" \
		--compare "our recipe, start learned 10× slower (start_lr_scale 0.1)=runs/catching_start_slow" \
		--compare "the previous shipped model (fixed damping λ = 3, no task curvature, 12 000 steps)=$(PREVIOUS)"
	$(BIN)/python benchmarks/optimality_gap.py $(SHIPPED) --states 200 --out docs/results.md
	$(BIN)/python benchmarks/catching_simulation.py --model "ours (shipped)=$(SHIPPED)" \
		--throws 1000 --grid-states 500 --sweep-throws 100 --sweep-models 1 --workers 2
	$(BIN)/python benchmarks/catching_envelope.py --model "ours (shipped)=" \
		--model "the paper's recipe as written=runs/catching_paper" \
		--model "the previous shipped model (λ = 3)=$(PREVIOUS)" --throws 200 --compare-throws 100 --workers 2 \
		--out docs/results.md
	$(BIN)/python benchmarks/static_bat.py --out docs/results.md
	$(BIN)/python benchmarks/catching_timing.py

clean:
	rm -rf $(VENV) $(CROC) $(SMOKE) dist .pytest_cache .hypothesis
