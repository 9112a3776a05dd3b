# jmbrl: every target sets up .venv from pyproject.toml when it is missing or stale.
#
# The CPython versions the pinned stack has wheels for, all tested (requires-python and the
# classifiers in pyproject.toml say the same; tests/test_install.py checks it). .venv is made
# with PYTHON=... when given, else with the first of PYTHON_CANDIDATES that is one of them. A
# .venv left by a setup that did not finish, or made by another Python, is made again.
PY_VERSIONS       := 3.11 3.12 3.13
PYTHON_CANDIDATES := python3.11 python3.12 python3.13 python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
# pytest-xdist workers; CI and the dev machines have 2 cores
WORKERS ?= 2

# "cpython-3.11" for the interpreter $(1); nothing when it does not run
py_version = $(if $(1),$(shell $(1) -c 'import sys; print(sys.implementation.name + "-%d.%d" % sys.version_info[:2])' 2>/dev/null))
# $(1) when it is a supported CPython, else nothing
if_supported = $(if $(filter $(PY_VERSIONS:%=cpython-%),$(call py_version,$(1))),$(1))
# the first supported candidate, looked up once and only when .venv is (re)made
PYTHON ?= $(eval PYTHON := $(firstword $(foreach p,$(PYTHON_CANDIDATES),$(call if_supported,$(p)))))$(PYTHON)
explicit := $(filter command line environment%,$(origin PYTHON))
# the problem, in one line, when there is no interpreter to make .venv with
no_python = $(if $(explicit),PYTHON=$(PYTHON) is $(or $(call py_version,$(PYTHON)),not a Python that runs),no supported Python on PATH ($(foreach p,$(PYTHON_CANDIDATES),$(p): $(or $(call py_version,$(p)),none)))). jmbrl needs CPython $(firstword $(PY_VERSIONS)) to $(lastword $(PY_VERSIONS)): install one or pass PYTHON=/path/to/python3.x
pip_runs = $(shell $(PY) -m pip --version >/dev/null 2>&1 && echo yes)
# .venv is kept when its setup finished, its python and pip run, its python is supported
# and, when PYTHON=... is given, of the same version
venv_kept = $(and $(wildcard $(STAMP)),$(call if_supported,$(PY)),$(pip_runs),$(if $(explicit),$(filter $(call py_version,$(PY)),$(call py_version,$(PYTHON))),yes))
venv_problem = $(if $(wildcard $(STAMP)),$(if $(call if_supported,$(PY)),$(if $(pip_runs),it has $(call py_version,$(PY)) and PYTHON=$(PYTHON) is $(call py_version,$(PYTHON)),its pip does not run),its python is $(or $(call py_version,$(PY)),one that does not run)),a setup that did not finish left it)
make_venv = $(if $(call if_supported,$(PYTHON)),,$(error $(no_python)))$(if $(wildcard $(VENV)),echo "make: making $(VENV) again ($(venv_problem))" && rm -rf $(VENV) && )echo "make: $(PYTHON) -m venv $(VENV) ($(call py_version,$(PYTHON)))" && $(PYTHON) -m venv $(VENV)

.PHONY: run test test-jit lab notebooks bench multihost-demo lint format setup clean which-python FORCE

# set up again, however new the stamp, when .venv's python is gone (its interpreter removed)
# or PYTHON=... names another version than .venv's
$(STAMP): $(if $(realpath $(PY)),,FORCE)
ifneq ($(explicit),)
$(STAMP): $(if $(filter $(call py_version,$(PY)),$(call py_version,$(PYTHON))),,FORCE)
endif

$(STAMP): pyproject.toml
	@$(if $(venv_kept),,$(make_venv))
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ".[dev]"
	@$(PY) -c 'import sys; print(sys.version)' > $(STAMP)

setup: $(STAMP)

## make which-python: the interpreter `make setup` makes .venv with, and its version
which-python:
	@echo "$(or $(call if_supported,$(PYTHON)),$(error $(no_python))) $(call py_version,$(PYTHON))"

## make run: the default experiment (i2c-pendulum); ARGS="--seed 1" passes options
run: $(STAMP)
	$(PY) -m experiments.run $(ARGS)

## make test: the fast suite, jit disabled throughout (no `compiled` or `slow` test); the
## suite's own `make -n` calls see this Makefile's defaults, not this call's ARGS=... (make
## passes command-line variables on in MAKEFLAGS and in the environment)
test: $(STAMP)
	MAKEFLAGS= ARGS= JAX_DISABLE_JIT=1 JMBRL_JIT=0 $(PY) -m pytest -n $(WORKERS) --durations=15 \
		-m "not compiled and not slow" $(ARGS)

## make test-jit: the whole suite with jit on (the compiled and slow tests included)
test-jit: $(STAMP)
	MAKEFLAGS= ARGS= JMBRL_JIT=1 $(PY) -m pytest -n $(WORKERS) --durations=15 $(ARGS)

## make lab: JupyterLab on the notebooks in examples/ (installs the `notebook` extra once)
lab: $(STAMP)
	@$(PY) -c "import jupyterlab" 2>/dev/null || $(PY) -m pip install --quiet -e ".[dev,notebook]"
	$(VENV)/bin/jupyter lab examples/

## make notebooks: execute the notebooks in examples/ and save them with their outputs (they
## are committed so; the fast suite fails when one's code changed since: run this again)
notebooks: $(STAMP)
	$(PY) examples/execute_notebooks.py $(ARGS)

## make bench: benchmarks (results go in BENCHMARKS.md); TORCH_PYTHON=path/to/python (one with
## PyTorch) adds the A/B against the thesis's PyTorch SNGP. `make bench QUICK=1` passes --quick
## to every script (bench_sac's line has it always): tiny settings, the same code paths and JSON
## keys, a smoke test whose figures mean nothing, written to runs/bench-quick/ so that it never
## overwrites a real run's runs/bench/ (tests/test_bench_quick.py runs these lines as written)
bench_quick = $(if $(filter-out 0,$(QUICK)),--quick)
BENCH_OUT = runs/bench$(if $(bench_quick),-quick)
bench: $(STAMP)
	$(PY) -m benchmarks.bench_envs --out $(BENCH_OUT)/envs.json $(bench_quick) $(ARGS)
	$(PY) -m benchmarks.bench_envs --cores 1 --no-variants --out $(BENCH_OUT)/envs-1core.json $(bench_quick) $(ARGS)
	$(PY) -m benchmarks.bench_models --out $(BENCH_OUT)/models.json $(bench_quick) $(if $(TORCH_PYTHON),--torch-python $(TORCH_PYTHON),)
	$(PY) -m benchmarks.bench_i2c --out $(BENCH_OUT)/i2c.json $(bench_quick)
	$(PY) -m benchmarks.bench_i2c_model --out $(BENCH_OUT)/i2c_model.json $(bench_quick)
	$(PY) -m benchmarks.bench_sac --quick --out $(BENCH_OUT)/sac.json
	$(PY) -m benchmarks.bench_policies --out $(BENCH_OUT)/policies.json $(bench_quick)
	$(PY) -m benchmarks.bench_mbrl --qube --out $(BENCH_OUT)/mbrl.json $(bench_quick)

## make multihost-demo: I2C, roll-outs and SNGP training as one program over 2 processes on this
## machine (jax.distributed), checked against one process; writes runs/multihost/<ts>/
multihost-demo: $(STAMP)
	$(PY) -m experiments.run multihost-demo --out runs/multihost/$$(date +%Y%m%d-%H%M%S) $(ARGS)

lint: $(STAMP)
	$(PY) -m ruff check jmbrl experiments tests benchmarks
	$(PY) -m ruff format --check jmbrl experiments tests benchmarks

format: $(STAMP)
	$(PY) -m ruff format jmbrl experiments tests benchmarks
	$(PY) -m ruff check --fix jmbrl experiments tests benchmarks

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache

FORCE:
