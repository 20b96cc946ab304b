# Every target sets itself up: the first use creates .venv and installs pinned dependencies.
# GPU: make gpu-check EXTRAS=dev,cuda (installs jax[cuda12] into the same venv and checks that
# jax sees the GPU); every target given a cuda EXTRAS runs that check first. `make help`: it all.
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
# Unset SPEC / RESULTS: `make sweep` and `make report` only print what they would do.
SPEC    ?=
RESULTS ?=
DEFAULT_SPEC := experiments/table3.json
# Every sweep's results folder (RESULTS=all): the ones with the sweep.json a sweep writes, in
# experiments/results/'s groups.
ALL_RESULTS = $(patsubst %/sweep.json,%,$(wildcard $(addsuffix sweep.json,experiments/results/*/ \
  experiments/results/*/*/ experiments/results/*/*/*/)))
# A CUDA install checks that jax sees the GPU before anything runs on it.
GPU_CHECK := $(if $(findstring cuda,$(EXTRAS)),gpu-check)

.DEFAULT_GOAL := help
.PHONY: help train test test-all lint format eval sweep report index tensorboard gpu-check \
  bench-ppo bench-search bench-scale clean

help:
	@echo 'make train      PPO, then TPO branched from its checkpoint at rho*N (mode pair), into runs/<name>/'
	@echo '                  ENV=ant (tpo_jax/envs.py)  PRESET=paper|fast|smoke  MODE=pair|tpo|ppo'
	@echo '                  RESTORE=<checkpoint> (mode tpo)  NAME=<run>  ARGS="--FIELD VALUE ..."'
	@echo '                  PRESET=paper: Table 2, 4M steps, 128 envs x 16 steps (a CPU run of ant: ~35 h)'
	@echo '                  PRESET=fast: 50M steps, 2048 envs, minibatch 2048: for GPU throughput'
	@echo '                  PRESET=smoke: a whole run in a minute on CPU'
	@echo '                  ARGS=--dry-run: check it all and print the plan and its cost, start nothing'
	@echo '                  ARGS=--help: every config field as a flag, its meaning and valid values'
	@echo 'make eval       RUN=runs/<name>/tpo [ARGS="--episodes 10 --render episode.html"]: test-time'
	@echo '                  returns of a checkpoint (by default the run'"'"'s own eval/return episodes)'
	@echo 'make sweep      SPEC=experiments/<spec>.json [ARGS="--dry-run --set FIELD=VALUE ..."]'
	@echo '                  without SPEC: $(DEFAULT_SPEC)'"'"'s plan and cost (~55 h on one H100), nothing started'
	@echo 'make report     RESULTS="experiments/results/<group>/<name> ..." | RESULTS=all: figures and'
	@echo '                  tables again from saved results; without RESULTS: what it would rewrite, nothing'
	@echo 'make index      experiments/results/INDEX.md from the results folders'
	@echo 'make tensorboard [RUN=runs/<name>] [PORT=6006]'
	@echo 'make gpu-check  EXTRAS=dev,cuda: jax'"'"'s backend and devices; fails when it sees no GPU'
	@echo 'make test       ruff, then the CPU test suite (about 7 min on 2 cores); make test-all: +slow'
	@echo 'make lint | format | clean | bench-ppo | bench-search | bench-scale (BENCHMARKS.md)'
	@echo 'EXTRAS=dev (default; CPU jax) or dev,cuda (jax[cuda12]); the venv is .venv'

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e ".[$(EXTRAS)]"
	@touch $@

train: $(STAMP) $(GPU_CHECK)
	$(BIN)/python -m tpo_jax.train $(if $(ENV),--env $(ENV)) $(if $(PRESET),--preset $(PRESET)) \
	  $(if $(MODE),--mode $(MODE)) $(if $(RESTORE),--restore $(RESTORE)) \
	  $(if $(NAME),--name $(NAME)) $(ARGS)

# Test modules are spread over one worker per core (pytest-xdist); a module's tests stay together,
# so its fixtures are built once.
test: $(STAMP)
	$(BIN)/ruff check tpo_jax tests benchmarks experiments
	$(BIN)/ruff format --check tpo_jax tests benchmarks experiments
	$(BIN)/python -m pytest -n auto --dist loadfile --no-loadscope-reorder

test-all: $(STAMP)
	$(BIN)/python -m pytest -n auto --dist loadfile --no-loadscope-reorder -m "slow or not slow"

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

gpu-check: $(STAMP)
	$(BIN)/python -m tpo_jax.gpu_check

sweep: $(STAMP) $(GPU_CHECK)
ifeq ($(strip $(SPEC)),)
	$(BIN)/python -m tpo_jax.sweep run $(DEFAULT_SPEC) --dry-run $(ARGS)
	@echo 'make sweep: nothing started; the plan above is $(DEFAULT_SPEC)'"'"'s. Run a spec with'
	@echo '  make sweep SPEC=experiments/<spec>.json (its plan alone: ARGS=--dry-run)'
else
	$(BIN)/python -m tpo_jax.sweep run $(SPEC) $(ARGS)
endif

# Every results folder's report/, then README.md's status table from them (tpo_jax/status.py).
report: $(STAMP)
ifeq ($(strip $(RESULTS)),)
	$(BIN)/python -m tpo_jax.sweep report --dry-run $(ALL_RESULTS)
	$(BIN)/python -m tpo_jax.status --check || true
	@echo 'make report: nothing written. Redraw one: make report RESULTS=experiments/results/<group>/<name>;'
	@echo '  all of the above and the README status table: make report RESULTS=all (a few minutes on two CPU cores)'
else
	$(BIN)/python -m tpo_jax.sweep report $(if $(filter all,$(RESULTS)),$(ALL_RESULTS),$(RESULTS))
	$(BIN)/python -m tpo_jax.status
endif

# experiments/results/INDEX.md from the results folders (tests/test_results_index.py checks it).
index: $(STAMP)
	$(BIN)/python -m tpo_jax.results_index

bench-ppo: $(STAMP) $(GPU_CHECK)
	$(BIN)/python benchmarks/bench_ppo.py --env $(or $(ENV),ant) $(ARGS)

bench-search: $(STAMP) $(GPU_CHECK)
	$(BIN)/python benchmarks/bench_search.py --env $(or $(ENV),ant) $(ARGS)

bench-scale: $(STAMP) $(GPU_CHECK)
	$(BIN)/python benchmarks/bench_scale.py --env $(or $(ENV),ant) $(ARGS)

clean:
	rm -rf $(VENV) .cache .pytest_cache
