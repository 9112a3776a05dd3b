# jmbrl: every target sets up .venv from pyproject.toml when it is missing or stale.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
# pytest-xdist workers; CI and the dev machines have 2 cores
WORKERS ?= 2

.PHONY: run test test-jit lab bench multihost-demo lint format setup clean

$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ".[dev]"
	@touch $(STAMP)

setup: $(STAMP)

## make run: the default experiment (i2c-pendulum); ARGS="--seed 1" passes options
run: $(STAMP)
	$(PY) -m experiments.run $(ARGS)

## make test: the fast suite, jit disabled throughout (no `compiled` or `slow` test); the
## suite's own `make -n` calls see this Makefile's defaults, not this call's VAR=value
test: $(STAMP)
	MAKEFLAGS= JAX_DISABLE_JIT=1 JMBRL_JIT=0 $(PY) -m pytest -n $(WORKERS) --durations=15 \
		-m "not compiled and not slow" $(ARGS)

## make test-jit: the whole suite with jit on (the compiled and slow tests included)
test-jit: $(STAMP)
	MAKEFLAGS= JMBRL_JIT=1 $(PY) -m pytest -n $(WORKERS) --durations=15 $(ARGS)

## make lab: JupyterLab on the notebooks in examples/ (installs the `notebook` extra once)
lab: $(STAMP)
	@$(PY) -c "import jupyterlab" 2>/dev/null || $(PY) -m pip install --quiet -e ".[dev,notebook]"
	$(VENV)/bin/jupyter lab examples/

## make bench: benchmarks (results go in BENCHMARKS.md); TORCH_PYTHON=path/to/python (one with
## PyTorch) adds the A/B against the thesis's PyTorch SNGP
bench: $(STAMP)
	$(PY) -m benchmarks.bench_envs --out runs/bench/envs.json $(ARGS)
	$(PY) -m benchmarks.bench_envs --cores 1 --no-variants --out runs/bench/envs-1core.json $(ARGS)
	$(PY) -m benchmarks.bench_models --out runs/bench/models.json $(if $(TORCH_PYTHON),--torch-python $(TORCH_PYTHON),)
	$(PY) -m benchmarks.bench_i2c --out runs/bench/i2c.json
	$(PY) -m benchmarks.bench_i2c_model --out runs/bench/i2c_model.json
	$(PY) -m benchmarks.bench_sac --quick --out runs/bench/sac.json
	$(PY) -m benchmarks.bench_policies --out runs/bench/policies.json
	$(PY) -m benchmarks.bench_mbrl --qube --out runs/bench/mbrl.json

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
