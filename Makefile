# Every target sets itself up: the first use creates .venv and installs pinned dependencies.
# GPU: make train EXTRAS=dev,cuda   (installs jax[cuda12] into the same venv)
PYTHON  ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
comma   := ,
EXTRAS  ?= dev
STAMP   := $(VENV)/.installed-$(subst $(comma),-,$(EXTRAS))
# Unset ENV/PRESET/MODE pass nothing, so train.py's defaults apply (ant, paper, pair; tpo with
# RESTORE) and `make train NAME=<name> ARGS=--resume` takes them from the run's config.json.
ENV     ?=
PRESET  ?=
MODE    ?= $(if $(RESTORE),tpo)
ARGS    ?=
PORT    ?= 6006
SPEC    ?= experiments/table3.json
# Every sweep's results folder (the ones with a sweep.json), in experiments/results/'s groups.
RESULTS ?= $(patsubst %/sweep.json,%,$(wildcard $(addsuffix sweep.json,experiments/results/*/ \
  experiments/results/*/*/ experiments/results/*/*/*/)))

.PHONY: train test test-all lint format eval sweep report index tensorboard bench-ppo bench-search bench-scale clean

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e ".[$(EXTRAS)]"
	@touch $@

train: $(STAMP)
	$(BIN)/python -m tpo_jax.train $(if $(ENV),--env $(ENV)) $(if $(PRESET),--preset $(PRESET)) \
	  $(if $(MODE),--mode $(MODE)) $(if $(RESTORE),--restore $(RESTORE)) \
	  $(if $(NAME),--name $(NAME)) $(ARGS)

# Test modules are spread over one worker per core (pytest-xdist); a module's tests stay together,
# so its fixtures are built once.
test: $(STAMP)
	$(BIN)/ruff check tpo_jax tests benchmarks experiments
	$(BIN)/ruff format --check tpo_jax tests benchmarks experiments
	$(BIN)/python -m pytest -n auto --dist loadfile

test-all: $(STAMP)
	$(BIN)/python -m pytest -n auto --dist loadfile -m "slow or not slow"

lint: $(STAMP)
	$(BIN)/ruff check tpo_jax tests benchmarks experiments
	$(BIN)/ruff format --check tpo_jax tests benchmarks experiments

format: $(STAMP)
	$(BIN)/ruff format tpo_jax tests benchmarks experiments

eval: $(STAMP)
	$(if $(RUN),,$(error usage: make eval RUN=runs/<name>/tpo (a pair run's branch; runs/<name> in modes tpo, ppo) [ARGS="--episodes 10 --render episode.html"]))
	$(BIN)/python -m tpo_jax.evaluate $(RUN) $(ARGS)

tensorboard: $(VENV)/.installed-tensorboard
	$(BIN)/tensorboard --logdir $(or $(RUN),runs) --port $(PORT)

$(VENV)/.installed-tensorboard: $(STAMP)
	$(BIN)/python -m pip install -q -e ".[tensorboard]"
	@touch $@

sweep: $(STAMP)
	$(BIN)/python -m tpo_jax.sweep run $(SPEC) $(ARGS)

# Every results folder's report/, then README.md's status table from them (tpo_jax/status.py).
report: $(STAMP)
	$(BIN)/python -m tpo_jax.sweep report $(RESULTS)
	$(BIN)/python -m tpo_jax.status

# experiments/results/INDEX.md from the results folders (tests/test_results_index.py checks it).
index: $(STAMP)
	$(BIN)/python -m tpo_jax.results_index

bench-ppo: $(STAMP)
	$(BIN)/python benchmarks/bench_ppo.py --env $(or $(ENV),ant) $(ARGS)

bench-search: $(STAMP)
	$(BIN)/python benchmarks/bench_search.py --env $(or $(ENV),ant) $(ARGS)

bench-scale: $(STAMP)
	$(BIN)/python benchmarks/bench_scale.py --env $(or $(ENV),ant) $(ARGS)

clean:
	rm -rf $(VENV) .cache .pytest_cache
