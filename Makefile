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

.PHONY: setup run test test-slow lint bench
setup: $(STAMP)

run: $(STAMP)
	$(BIN)/uavjax sweep --out runs/default

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/lint-imports

test: $(STAMP) lint
	# Two workers: XLA:CPU compiles a mission on about one core for minutes; tests/conftest.py says which tests start first.
	JAX_COMPILATION_CACHE_DIR=$(CURDIR)/.jax_cache $(BIN)/python -m pytest -q -ra --durations=15 -n 2 --dist loadgroup --no-loadscope-reorder -m "not slow"

# The statistical checks over hundreds of worlds (avoidance laws against poles and movers): ~20 min on 2 cores.
test-slow: $(STAMP)
	JAX_COMPILATION_CACHE_DIR=$(CURDIR)/.jax_cache $(BIN)/python -m pytest -q -ra --durations=15 -n 2 -m slow

bench: $(STAMP)
	$(BIN)/uavjax bench --worlds 256,1024 --steps 500
