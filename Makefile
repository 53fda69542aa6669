# Two commands on a fresh machine: `make train` and `make test`. Both install what is missing first.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
# The default job: DDPG (fast preset) on cartpole_swingup, sized for a 2-core CPU in ~10 minutes. On
# the CPU an evaluation (8 episodes there) costs less than the training between two, so it
# evaluates every 10 K steps.
TRAIN_ARGS ?= --env cartpole_swingup --algo ddpg --preset fast --seed 0 --total-steps 150000 --set eval_every=10000 --out runs/default --overwrite

.PHONY: install train test lint bench clean

install: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	touch $(STAMP)

train: $(STAMP)
	$(VENV)/bin/ddpg-jax train $(TRAIN_ARGS)

# Two workers (pytest-xdist), each test file on one of them, so a module's fixtures are built once:
# on 2 cores the suite takes about half its one-process time (24 vs 47 min), mostly XLA's single-threaded
# compiles. TEST_WORKERS=0 runs it in one process.
TEST_WORKERS ?= 2
test: $(STAMP)
	JAX_PLATFORMS=cpu $(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadfile tests

lint: $(STAMP)
	$(VENV)/bin/ruff check ddpg_jax envs tests experiments
	$(VENV)/bin/ruff format --check ddpg_jax envs tests experiments

bench: $(STAMP)
	$(PY) -m experiments.bench.run

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
