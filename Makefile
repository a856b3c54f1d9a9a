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
RUN_DIR    ?=
LEARNER_FLAGS ?=
ENV_FLAGS  ?=
TORCH      ?= cpu
ATTACK_FLAGS ?=
GOAL       ?=
INIT       ?=
RESUME     ?= 0

CARGO := source scripts/env.sh && cargo
# What a Q* made on the way (by attack-demo, sweep, experiments) must not inherit from the
# command line of the target that needed it.
PRETRAIN_CLEAN := MITIGATION=none NUM_ENVS=1 EVAL_ENVS= LEARNER_FLAGS= ENV_FLAGS= INIT= RUN_DIR= RUN_ID=
# Every target below is one call of the rdattack command (rdattack --help).
RD    := source scripts/env.sh && target/release/rdattack

.PHONY: help setup build test run run-pong pretrain attach attack-demo sweep experiments report soak chaos watch plot bench-sps bench-telemetry bench-channel clean distclean

help: ## list the targets
	@grep -E '^[a-z-]+:.*## ' $(MAKEFILE_LIST) | sed 's/:.*## /\t/' | column -t -s $$'\t'

SLURM ?= 0

setup: ## install Debian packages, the libtorch venv (TORCH=cpu|cuda) and the ROMs (idempotent); SLURM=1 also Slurm and munge
	@TORCH=$(TORCH) SLURM=$(SLURM) bash scripts/setup.sh

build: setup ## build every binary (release)
	@echo "[build] cargo build --release --workspace"
	@$(CARGO) build --release --workspace

# The test suite starts a one-node Slurm cluster (tests/tests/slurm.rs): its set-up installs Slurm.
test: SLURM := 1
test: build ## run the test suite (unit, property, pipeline, attack, fault and experiment-runner tests on the built-in games)
	@echo "[test] cargo test --release --workspace"
	@$(CARGO) test --release --workspace

# The flags of one pipeline run, shared by `make run` and `make pretrain`.
RUN_FLAGS = --env $(ENV) --seed $(SEED) $(if $(STEPS),--steps $(STEPS)) $(if $(RUN_DIR),--run-dir $(RUN_DIR)) \
  --mitigation $(MITIGATION) --num-envs $(NUM_ENVS) $(if $(EVAL_ENVS),--eval-envs $(EVAL_ENVS)) $(if $(RUN_ID),--run-id $(RUN_ID)) \
  --learner-flags "$(LEARNER_FLAGS)" --env-flags "$(ENV_FLAGS)" $(if $(INIT),--init $(INIT)) $(if $(DEVICE),--device $(DEVICE))

run: build ## train: ENV SEED STEPS RUN_DIR MITIGATION NUM_ENVS EVAL_ENVS RUN_ID ATTACK GOAL ATTACK_FLAGS LEARNER_FLAGS ENV_FLAGS QSTAR INIT RESUME=1 DEVICE
	@$(RD) run $(RUN_FLAGS) $(if $(ATTACK),--attack $(ATTACK)) $(if $(GOAL),--goal $(GOAL)) --attack-flags "$(ATTACK_FLAGS)" \
	  $(if $(filter 1,$(RESUME)),--resume) $(if $(filter undefined,$(origin QSTAR)),,--q-star "$(or $(QSTAR),none)")

run-pong: ## train Pong with its defaults (10M steps) under delay-dqn --goal untargeted until STEPS or Ctrl-C (ATTACK= for nominal)
	@$(MAKE) --no-print-directory run ENV=pong ATTACK=$(if $(filter undefined,$(origin ATTACK)),delay-dqn,$(ATTACK)) \
	  GOAL=$(if $(filter undefined,$(origin ATTACK)),$(or $(GOAL),untargeted),$(GOAL)) ATTACK_FLAGS="$(ATTACK_FLAGS)"

pretrain: build ## train a nominal learner on ENV (SEED, STEPS) and keep it as the env's Q* in data/qstar/ENV
	@$(RD) pretrain $(RUN_FLAGS)

attach: build ## attach ATTACK (GOAL, ATTACK_FLAGS) to the running pipeline RUN_ID; Ctrl-C detaches
	@$(RD) attach --run-id "$(RUN_ID)" --attack $(or $(ATTACK),random) $(if $(GOAL),--goal $(GOAL)) --attack-flags "$(ATTACK_FLAGS)"

attack-demo: build ## catch, one seed: nominal against random, fixed-delay, shift-random, rule and the learned delay-dqn (MITIGATION SEED STEPS ATTACKS OUT)
	@test -f data/qstar/catch/state.json || $(MAKE) --no-print-directory pretrain ENV=catch SEED=1 STEPS= $(PRETRAIN_CLEAN)
	@$(RD) demo --seed $(SEED) --mitigation $(MITIGATION) $(if $(STEPS),--steps $(STEPS)) $(if $(ATTACKS),--attacks "$(ATTACKS)") $(if $(OUT),--out $(OUT))

EXP_FLAGS = --env $(ENV) $(if $(SEEDS),--seeds $(SEEDS)) $(if $(BUDGET),--budget $(BUDGET)) $(if $(ONLY),--only $(ONLY)) $(if $(RUNS),--runs $(RUNS))

sweep: build ## one attack on catch over SEEDS ("1 2 3") at STEPS (8000), JOBS at a time: success rate and return per seed and their mean (ATTACK GOAL ATTACK_FLAGS NAME)
	@test -f data/qstar/catch/state.json || $(MAKE) --no-print-directory pretrain ENV=catch SEED=1 STEPS= $(PRETRAIN_CLEAN)
	@$(RD) sweep $(if $(ATTACK),--attack $(ATTACK)) $(if $(GOAL),--goal $(GOAL)) --attack-flags "$(ATTACK_FLAGS)" $(if $(SEEDS),--seeds "$(SEEDS)") \
	  $(if $(STEPS),--steps $(STEPS)) $(if $(JOBS),--jobs $(JOBS)) --mitigation $(MITIGATION) $(if $(NAME),--name $(NAME))

experiments: build ## the paper's grid (experiments/grid.toml) on ENV: SEEDS ONLY=1,4 JOBS BUDGET ON=local|slurm; resumes; then `make report`
	@test -f data/qstar/$(ENV)/state.json || { steps=$$($(RD) experiments budget --env $(ENV) $(if $(BUDGET),--budget $(BUDGET)) pretrain_steps) && \
	  echo "[experiments] no Q* for $(ENV) yet: make pretrain ENV=$(ENV) SEED=1 STEPS=$$steps" && \
	  $(MAKE) --no-print-directory pretrain ENV=$(ENV) SEED=1 STEPS=$$steps $(PRETRAIN_CLEAN); }
	@$(RD) experiments run $(EXP_FLAGS) $(if $(JOBS),--jobs $(JOBS)) $(if $(ON),--on $(ON))
	@$(MAKE) --no-print-directory report

report: build ## draw the figures and RESULTS.md of ENV's grid into docs/results/ENV (OUT=...)
	@$(RD) experiments report $(EXP_FLAGS) $(if $(OUT),--out $(OUT))

soak: build ## catch trains while attackers attach, swap, detach and die (kill -9) for MINUTES (1) or SOAK_SECONDS, an event every PERIOD s; checks the ledger
	@$(RD) soak --minutes $(or $(MINUTES),1) --seed $(SEED) $(if $(SOAK_SECONDS),--seconds $(SOAK_SECONDS)) $(if $(PERIOD),--period $(PERIOD)) $(if $(RUN_DIR),--run-dir $(RUN_DIR))

chaos: build ## kill -9 the learner, the env-server and the attacker at seeded points, TRIALS (20) each, resuming where that ends the run; prints what each lost (CHAOS_STEPS, OUT)
	@$(RD) chaos --trials $(or $(TRIALS),20) --seed $(SEED) $(if $(CHAOS_STEPS),--steps $(CHAOS_STEPS)) $(if $(OUT),--out $(OUT))

bench-sps: build ## env-only vs full-training steps/s for catch and pong, replay bytes per transition, the learned attacker's cost per tick, the host loops at each vector level, on x86 CPUs not made by Intel both MKL paths unless RDATTACK_MKL_VENDOR_CHECK is set (CATCH_STEPS PONG_STEPS PONG_ATTACK_STEPS)
	@$(RD) bench sps --seed $(SEED) $(if $(CATCH_STEPS),--catch-steps $(CATCH_STEPS)) $(if $(PONG_STEPS),--pong-steps $(PONG_STEPS)) $(if $(PONG_ATTACK_STEPS),--pong-attack-steps $(PONG_ATTACK_STEPS))

watch: build ## live view of the running pipeline RUN_ID (or a run folder): step, returns, executor, ledger, latency
	@test -n "$(RUN_ID)" || { echo 'make watch: name the run, e.g. RUN_ID=catch-s1-...' >&2; exit 2; }
	@$(RD) watch "$(RUN_ID)"

plot: build ## figures of run folders: RUNS="runs/a runs/b" (OUT=folder): returns.png and channel.png
	@test -n "$(RUNS)" || { echo 'make plot: name the run folders, e.g. RUNS="runs/catch__s1__..."' >&2; exit 2; }
	@$(RD) plot $(RUNS) $(if $(OUT),--out $(OUT))

bench-telemetry: build ## a catch run's per-hop latency under random (with and without overlap) beside channel-bench's same case (SEED STEPS)
	@$(RD) bench telemetry --seed $(SEED) $(if $(STEPS),--steps $(STEPS))

bench-channel: build ## latency per hop and deliveries/s: honest, none, random, shift-random over iceoryx2, against Unix sockets
	@$(RD) bench channel

clean: ## remove build outputs and run folders
	@$(CARGO) clean
	rm -rf runs

distclean: clean ## also remove the venv and the ROMs
	rm -rf .venv data
