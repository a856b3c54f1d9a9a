# rdattack: reward-delay attacks on deep RL over a zero-copy iceoryx2 pipeline.
# `make run-pong` trains Pong; `make test` runs the test suite. Every target first runs
# `make setup`, which installs what is missing and skips what is there.

SHELL := /bin/bash
.DEFAULT_GOAL := help

ENV        ?= catch
SEED       ?= 1
STEPS      ?=
MITIGATION ?= none
NUM_ENVS   ?= 1
EVAL_ENVS  ?=
RUN_ID     ?=
RUN_DIR    ?= runs/$(ENV)__s$(SEED)__$(shell date +%s)
LEARNER_FLAGS ?=
ENV_FLAGS  ?=
TORCH      ?= cpu
ATTACK_FLAGS ?=
GOAL       ?=
INIT       ?=
RESUME     ?= 0

CARGO := source scripts/env.sh && cargo

.PHONY: help setup build test run run-pong pretrain attach attack-demo sweep experiments report soak bench-sps bench-channel clean distclean

help: ## list the targets
	@grep -E '^[a-z-]+:.*## ' $(MAKEFILE_LIST) | sed 's/:.*## /\t/' | column -t -s $$'\t'

setup: ## install Debian packages, the libtorch venv (TORCH=cpu|cuda) and the ROMs (idempotent)
	@TORCH=$(TORCH) bash scripts/setup.sh

build: setup ## build every binary (release)
	@echo "[build] cargo build --release --workspace"
	@$(CARGO) build --release --workspace

test: build ## run the test suite (unit, property, pipeline, attack, fault and experiment-runner tests on the built-in games)
	@echo "[test] cargo test --release --workspace"
	@$(CARGO) test --release --workspace

run: build ## train: ENV SEED STEPS RUN_DIR MITIGATION NUM_ENVS EVAL_ENVS RUN_ID ATTACK GOAL ATTACK_FLAGS LEARNER_FLAGS ENV_FLAGS
	@ENV=$(ENV) SEED=$(SEED) STEPS=$(STEPS) RUN_DIR=$(RUN_DIR) MITIGATION=$(MITIGATION) \
	  NUM_ENVS=$(NUM_ENVS) EVAL_ENVS=$(EVAL_ENVS) RUN_ID=$(RUN_ID) ATTACK=$(ATTACK) GOAL=$(GOAL) ATTACK_FLAGS="$(ATTACK_FLAGS)" \
	  INIT=$(INIT) RESUME=$(RESUME) $(if $(filter undefined,$(origin QSTAR)),,QSTAR=$(QSTAR)) \
	  LEARNER_FLAGS="$(LEARNER_FLAGS)" ENV_FLAGS="$(ENV_FLAGS)" bash scripts/run.sh

run-pong: ## train Pong with its defaults (10M steps) under delay-dqn --goal untargeted until STEPS or Ctrl-C (ATTACK= for nominal)
	@$(MAKE) --no-print-directory run ENV=pong ATTACK=$(if $(filter undefined,$(origin ATTACK)),delay-dqn,$(ATTACK)) \
	  GOAL=$(if $(filter undefined,$(origin ATTACK)),$(or $(GOAL),untargeted),$(GOAL)) ATTACK_FLAGS="$(ATTACK_FLAGS)"

pretrain: build ## train a nominal learner on ENV (SEED, STEPS) and keep it as the env's Q* in data/qstar/ENV
	@$(MAKE) --no-print-directory run ENV=$(ENV) SEED=$(SEED) STEPS=$(STEPS) ATTACK= QSTAR= RUN_DIR=runs/pretrain-$(ENV)__s$(SEED)
	@rm -rf data/qstar/$(ENV).tmp && mkdir -p data/qstar && cp -r runs/pretrain-$(ENV)__s$(SEED)/checkpoint data/qstar/$(ENV).tmp
	@rm -rf data/qstar/$(ENV) && mv data/qstar/$(ENV).tmp data/qstar/$(ENV)
	@python3 -c "import json; s=json.load(open('runs/pretrain-$(ENV)__s$(SEED)/summary.json')); print('[pretrain] Q* for $(ENV): data/qstar/$(ENV) (final evaluation return', s['final_eval_return'], 'at step', s['global_step'], ')')"

attach: build ## attach ATTACK (GOAL, ATTACK_FLAGS) to the running pipeline RUN_ID; Ctrl-C detaches
	@test -n "$(RUN_ID)" || { echo "make attach needs RUN_ID=<the run id printed by make run>"; exit 2; }
	@source scripts/env.sh && target/release/attacker --run-id $(RUN_ID) --strategy $(or $(ATTACK),random) $(if $(GOAL),--goal $(GOAL)) $(ATTACK_FLAGS)

attack-demo: build ## catch, one seed: nominal against random, fixed-delay, shift-random, rule and the learned delay-dqn (MITIGATION=...)
	@test -f data/qstar/catch/state.json || $(MAKE) --no-print-directory pretrain ENV=catch SEED=1
	@MITIGATION=$(MITIGATION) SEED=$(SEED) bash scripts/attack-demo.sh

EXP := source scripts/env.sh && target/release/rdattack-experiments
EXP_FLAGS = --env $(ENV) $(if $(SEEDS),--seeds $(SEEDS)) $(if $(BUDGET),--budget $(BUDGET)) $(if $(ONLY),--only $(ONLY)) $(if $(RUNS),--runs $(RUNS))

sweep: build ## one attack on catch over SEEDS ("1 2 3") at STEPS (8000), JOBS at a time: success rate and return per seed and their mean (ATTACK ATTACK_FLAGS NAME)
	@test -f data/qstar/catch/state.json || $(MAKE) --no-print-directory pretrain ENV=catch SEED=1
	@ATTACK=$(ATTACK) ATTACK_FLAGS="$(ATTACK_FLAGS)" SEEDS="$(SEEDS)" STEPS=$(STEPS) JOBS=$(JOBS) MITIGATION=$(MITIGATION) NAME=$(NAME) bash scripts/sweep.sh

experiments: build ## the paper's grid (experiments/grid.toml) on ENV: SEEDS ONLY=1,4 JOBS BUDGET; resumes; then `make report`
	@if [ ! -f data/qstar/$(ENV)/state.json ]; then \
	  steps=$$($(EXP) budget --env $(ENV) $(if $(BUDGET),--budget $(BUDGET)) pretrain_steps) && \
	  echo "[experiments] no Q* for $(ENV) yet: make pretrain ENV=$(ENV) SEED=1 STEPS=$$steps" && \
	  $(MAKE) --no-print-directory pretrain ENV=$(ENV) SEED=1 STEPS=$$steps; fi
	@$(EXP) run $(EXP_FLAGS) $(if $(JOBS),--jobs $(JOBS))
	@$(MAKE) --no-print-directory report

report: build ## draw the figures and RESULTS.md of ENV's grid into docs/results/ENV (OUT=...)
	@$(EXP) report $(EXP_FLAGS) $(if $(OUT),--out $(OUT))

soak: build ## catch trains while attackers attach, swap, detach and die (kill -9) for MINUTES (1); checks the ledger
	@MINUTES=$(or $(MINUTES),1) SEED=$(SEED) bash scripts/soak.sh

bench-sps: build ## env-only vs full-training steps/s for catch and pong, replay bytes per transition, the learned attacker's cost per tick
	@bash scripts/bench-sps.sh

bench-channel: build ## latency per hop and deliveries/s: honest, none, random, shift-random over iceoryx2, against Unix sockets
	@mkdir -p runs
	@source scripts/env.sh && target/release/channel-bench run --out runs/bench-channel.json

clean: ## remove build outputs and run folders
	@$(CARGO) clean
	rm -rf runs

distclean: clean ## also remove the venv and the ROMs
	rm -rf .venv data
