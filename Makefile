# Quick start:  make run   (set up .venv, run the built-in default sweep)
#               make test  (set up .venv, run ruff, the import-layer contract and the test suite)
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[dev]'
	touch $(STAMP)

.PHONY: setup run test test-slow lint bench crazyflow-env bench-crazyflow
setup: $(STAMP)

run: $(STAMP)
	$(BIN)/uavjax sweep --out runs/default

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/lint-imports

test: $(STAMP) lint
	# Two workers on two cores: three were as fast on a developer's 2-core machine, but CI's machine took
	# 1.4x that machine's time with three, against 0.9-1.0x with two. tests/conftest.py says which tests start first.
	JAX_COMPILATION_CACHE_DIR=$(CURDIR)/.jax_cache $(BIN)/python -m pytest -q -ra --durations=15 -n 2 --dist loadgroup --no-loadscope-reorder -m "not slow"

# The statistical checks over hundreds of worlds (avoidance laws against poles and movers) and the real
# mission program sharded over four host devices (their times: README, "Figures").
test-slow: $(STAMP)
	JAX_COMPILATION_CACHE_DIR=$(CURDIR)/.jax_cache $(BIN)/python -m pytest -q -ra --durations=15 -n 2 -m slow

bench: $(STAMP)
	$(BIN)/uavjax bench --worlds 256,1024 --steps 500

# crazyflow (the peer simulator, analytic dynamics) pins a jax other than uavjax's, so it gets its own
# environment; `uavjax bench --stages crazyflow` runs it there, beside uavjax's flight loop in the same run.
CF_VENV := .venv-crazyflow
$(CF_VENV)/.installed:
	test -x $(CF_VENV)/bin/python || $(PY) -m venv $(CF_VENV)
	$(CF_VENV)/bin/pip install -q crazyflow
	touch $@
crazyflow-env: $(CF_VENV)/.installed

bench-crazyflow: $(STAMP) $(CF_VENV)/.installed
	$(BIN)/uavjax bench --worlds 64,1024 --steps 5000 --stages closed_loop_analytic,crazyflow
