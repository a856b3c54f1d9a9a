#!/usr/bin/env bash
# Starts one rdattack pipeline: the env-server and the learner of one run, under one run id
# and one per-run integrity key, and waits for the learner. Ctrl-C stops both; the learner
# saves its checkpoint and summary first.
#
# Configured by environment variables (the Makefile's `make run` sets them):
#   ENV (catch | minatar-breakout | pong | breakout), SEED, STEPS (empty: the env's default),
#   RUN_DIR, MITIGATION (none | order | align), NUM_ENVS, EVAL_ENVS, RUN_ID,
#   LEARNER_FLAGS (more learner flags, e.g. "--reward-deadline 8 --missing-reward drop"),
#   ENV_FLAGS (more env-server flags), ATTACK (a strategy: attached from the first tick),
#   GOAL (untargeted | targeted, for ATTACK=delay-dqn or shift-dqn),
#   ATTACK_FLAGS (more attacker flags, e.g. "--delta 16 --disk 16"),
#   QSTAR (a Q* checkpoint: success rate in evaluation, target states for `rule`;
#   default data/qstar/$ENV when `make pretrain` made one), INIT (start the learner from
#   this checkpoint's network), RESUME=1 (continue the run in RUN_DIR from its checkpoint).
set -uo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh

ENV=${ENV:-catch}
SEED=${SEED:-1}
STEPS=${STEPS:-}
MITIGATION=${MITIGATION:-none}
NUM_ENVS=${NUM_ENVS:-1}
case "$ENV" in
  pong|breakout) EVAL_ENVS=${EVAL_ENVS:-1} ;;
  *) EVAL_ENVS=${EVAL_ENVS:-10} ;;
esac
RUN_DIR=${RUN_DIR:-runs/${ENV}__s${SEED}__$(date +%s)}
RUN_ID=${RUN_ID:-${ENV}-s${SEED}-$(date +%s)-$$}
BIN=${BIN:-target/release}

ATTACK=${ATTACK:-}
# GOAL (untargeted | targeted): the learned attackers' goal, handed to the attacker as --goal.
GOAL=${GOAL:-}
goal_flag=()
if [ -n "$GOAL" ]; then
  case "$GOAL" in
    untargeted|targeted) ;;
    *) echo "run.sh: GOAL=$GOAL: use untargeted or targeted" >&2; exit 2 ;;
  esac
  case "$ATTACK" in
    *-dqn) goal_flag=(--goal "$GOAL") ;;
    *) echo "run.sh: GOAL is for the learned attackers (ATTACK=delay-dqn or shift-dqn), not ATTACK=${ATTACK:-none}" >&2; exit 2 ;;
  esac
fi
for b in env-server learner attacker; do
  [ -x "$BIN/$b" ] || { echo "run.sh: $BIN/$b is missing: run 'make build' first" >&2; exit 2; }
done
mkdir -p "$RUN_DIR"
# The per-run secret for the reward integrity tags; handed to env-server and learner only.
RDATTACK_KEY=$(od -An -N32 -tx1 /dev/urandom | tr -d ' \n')
export RDATTACK_KEY

steps_flag=()
[ -n "$STEPS" ] && steps_flag=(--total-timesteps "$STEPS")
QSTAR=${QSTAR-data/qstar/$ENV}
qstar_flag=()
if [ -n "$QSTAR" ] && [ -f "$QSTAR/state.json" ]; then
  qstar_flag=(--q-star "$QSTAR")
elif [ -n "${QSTAR:-}" ] && [ "$QSTAR" != "data/qstar/$ENV" ]; then
  echo "run.sh: QSTAR=$QSTAR is not a checkpoint folder (no state.json); make one with 'make pretrain ENV=$ENV'" >&2; exit 2
fi
init_flag=()
[ -n "${INIT:-}" ] && init_flag=(--init "$INIT")
# RESUME=1: continue the run in RUN_DIR from its checkpoint (metrics.jsonl is appended to).
if [ "${RESUME:-0}" = 1 ]; then
  # A learner killed while replacing its checkpoint leaves the previous one as checkpoint.old.
  if [ ! -f "$RUN_DIR/checkpoint/state.json" ] && [ -f "$RUN_DIR/checkpoint.old/state.json" ]; then
    echo "[run] $RUN_DIR/checkpoint is incomplete; resuming from checkpoint.old (the one before it)" >&2
    rm -rf "$RUN_DIR/checkpoint" && mv "$RUN_DIR/checkpoint.old" "$RUN_DIR/checkpoint"
  fi
  [ -f "$RUN_DIR/checkpoint/state.json" ] || { echo "run.sh: RESUME=1 but $RUN_DIR/checkpoint has no checkpoint: give the RUN_DIR of the run to resume" >&2; exit 2; }
  init_flag+=(--resume "$RUN_DIR/checkpoint")
fi

echo "[run] env=$ENV seed=$SEED steps=${STEPS:-default} mitigation=$MITIGATION run_id=$RUN_ID run_dir=$RUN_DIR q_star=${qstar_flag[1]:-none} init=${INIT:-none}" >&2
attach_wait=()
[ -n "$ATTACK" ] && attach_wait=(--attach-wait-s 60)
echo "[run] attack=${ATTACK:-none attached}${GOAL:+ goal=$GOAL}" >&2
# shellcheck disable=SC2086
"$BIN/env-server" --env "$ENV" --run-id "$RUN_ID" --seed "$SEED" --num-envs "$NUM_ENVS" \
  --eval-envs "$EVAL_ENVS" --run-dir "$RUN_DIR" "${attach_wait[@]}" ${ENV_FLAGS:-} &
es=$!
# shellcheck disable=SC2086
"$BIN/learner" --env "$ENV" --run-id "$RUN_ID" --run-dir "$RUN_DIR" --seed "$SEED" \
  --mitigation "$MITIGATION" "${steps_flag[@]}" "${qstar_flag[@]}" "${init_flag[@]}" ${LEARNER_FLAGS:-} &
lp=$!
# The attacker never gets the key.
unset RDATTACK_KEY
ap=""
if [ -n "$ATTACK" ]; then
  # shellcheck disable=SC2086
  "$BIN/attacker" --run-id "$RUN_ID" --strategy "$ATTACK" --seed "$SEED" --run-dir "$RUN_DIR" "${qstar_flag[@]}" "${goal_flag[@]}" ${ATTACK_FLAGS:-} &
  ap=$!
fi

stop() { kill -INT "$lp" 2>/dev/null; kill -INT "$es" 2>/dev/null; [ -n "$ap" ] && kill -INT "$ap" 2>/dev/null; }
trap stop INT TERM

# Wait for the learner; if the env-server fails first, stop the learner and report it.
es_rc=""
while kill -0 "$lp" 2>/dev/null; do
  if [ -z "$es_rc" ] && ! kill -0 "$es" 2>/dev/null; then
    wait "$es"; es_rc=$?
    if [ "$es_rc" != 0 ]; then
      echo "[run] env-server failed (exit $es_rc); stopping the learner" >&2
      kill -TERM "$lp" 2>/dev/null
      wait "$lp" 2>/dev/null
      exit "$es_rc"
    fi
  fi
  if [ -n "$ap" ] && ! kill -0 "$ap" 2>/dev/null; then
    wait "$ap"; ap_rc=$?
    ap=""
    if [ "$ap_rc" != 0 ]; then
      # An attacked run whose attacker failed is not the experiment that was asked for.
      echo "[run] attacker failed (exit $ap_rc); stopping the run" >&2
      kill -INT "$lp" 2>/dev/null; wait "$lp" 2>/dev/null
      kill -TERM "$es" 2>/dev/null; wait "$es" 2>/dev/null
      exit "$ap_rc"
    fi
  fi
  sleep 0.2
done
wait "$lp"; rc=$?
if [ -z "$es_rc" ]; then
  # The learner told the env-server to stop; give it a moment, then make sure.
  for _ in $(seq 50); do kill -0 "$es" 2>/dev/null || break; sleep 0.1; done
  kill -TERM "$es" 2>/dev/null
  wait "$es" 2>/dev/null
fi
if [ -n "$ap" ]; then
  for _ in $(seq 50); do kill -0 "$ap" 2>/dev/null || break; sleep 0.1; done
  kill -TERM "$ap" 2>/dev/null
  wait "$ap" 2>/dev/null
fi
echo "[run] learner exit $rc; run folder $RUN_DIR" >&2
exit "$rc"
