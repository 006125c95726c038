# Two commands: `make demo` (the main job) and `make test`. Both build .venv on first use.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test lint bench clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e ".[dev,baselines,zoo,ray,mujoco]"
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/python -m rl_roa.apps.demo

# Threads for torch and BLAS in the tests (tests/numerics.py); CI runs 1 and 2. Passive
# OpenMP waits: spinning threads stall a 2-core machine shared with pytest's two workers.
RL_ROA_THREADS ?= 1
THREAD_ENV := RL_ROA_THREADS=$(RL_ROA_THREADS) OMP_NUM_THREADS=$(RL_ROA_THREADS) \
	MKL_NUM_THREADS=$(RL_ROA_THREADS) OPENBLAS_NUM_THREADS=$(RL_ROA_THREADS) OMP_WAIT_POLICY=PASSIVE

# Lint first: a lint error fails CI like a failing test.
test: lint
	$(THREAD_ENV) $(BIN)/python -m pytest -n 2 -q

lint: $(STAMP)
	$(BIN)/ruff check . && $(BIN)/ruff format --check .

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_morse.py

clean:
	rm -rf $(VENV) .pytest_cache
