#!/usr/bin/env bash
# Soak: a catch pipeline trains while attackers are attached, replaced, detached (SIGINT) and
# killed (-9) every few seconds; at the end the run is stopped with Ctrl-C and checked: the
# learner saved its checkpoint and summary, and the reward ledger reconciles.
# Knobs: MINUTES (1) or SOAK_SECONDS, SEED (1), PERIOD (seconds between events, 2), RUN_DIR.
set -uo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
SEED=${SEED:-1}
MINUTES=${MINUTES:-1}
PERIOD=${PERIOD:-2}
for v in MINUTES PERIOD ${SOAK_SECONDS:+SOAK_SECONDS}; do
  [[ ${!v} =~ ^[0-9]+$ && ${!v} -gt 0 ]] || { echo "soak: $v=${!v} is not a positive whole number (e.g. make soak MINUTES=5)" >&2; exit 2; }
done
[[ $SEED =~ ^[0-9]+$ ]] || { echo "soak: SEED=$SEED is not a whole number" >&2; exit 2; }
SOAK_SECONDS=${SOAK_SECONDS:-$((MINUTES * 60))}
RUN_DIR=${RUN_DIR:-runs/soak__s${SEED}__$(date +%s)}
RUN_ID=soak-$$-$(date +%s)
mkdir -p "$RUN_DIR"
strategies=(random shift-random fixed-delay none)

echo "[soak] catch, seed $SEED, ${SOAK_SECONDS}s, an event every ${PERIOD}s, run folder $RUN_DIR" >&2
ENV=catch SEED=$SEED STEPS=1000000000 RUN_ID=$RUN_ID RUN_DIR=$RUN_DIR QSTAR= \
  LEARNER_FLAGS="--no-progress --eval-every-episodes 100 --checkpoint-frequency 20000" \
  bash scripts/run.sh 2>"$RUN_DIR.log" &
run=$!
sleep 3
declare -A count=([attach]=0 [replaced]=0 [detached]=0 [killed]=0)
attackers=()
end=$((SECONDS + SOAK_SECONDS))
i=0
while [ $SECONDS -lt $end ]; do
  if ! kill -0 "$run" 2>/dev/null; then echo "[soak] the pipeline died; see $RUN_DIR.log" >&2; exit 1; fi
  s=${strategies[$((i % ${#strategies[@]}))]}
  target/release/attacker --run-id "$RUN_ID" --strategy "$s" --seed "$i" --run-dir "$RUN_DIR" 2>>"$RUN_DIR.attackers.log" &
  a=$!
  attackers+=("$a")
  count[attach]=$((count[attach] + 1))
  [ ${#attackers[@]} -gt 1 ] && count[replaced]=$((count[replaced] + 1))
  sleep "$PERIOD"
  case $((i % 3)) in
    0) kill -9 "$a" 2>/dev/null && count[killed]=$((count[killed] + 1)) ;;
    1) kill -INT "$a" 2>/dev/null && count[detached]=$((count[detached] + 1)) ;;
    2) ;; # left attached: the next attach replaces it
  esac
  sleep 1
  i=$((i + 1))
done
# A background job of a non-interactive shell ignores SIGINT: stop the pipeline with TERM.
kill -TERM "$run" 2>/dev/null
wait "$run"; rc=$?
for a in "${attackers[@]}"; do kill -INT "$a" 2>/dev/null; done
wait 2>/dev/null
echo "[soak] attaches ${count[attach]} (replacing ${count[replaced]}), detaches ${count[detached]}, kill -9 ${count[killed]}; pipeline exit $rc" >&2
python3 - "$RUN_DIR" "$rc" <<'PY'
import json, os, sys
d, rc = sys.argv[1], int(sys.argv[2])
s = json.load(open(os.path.join(d, "summary.json")))
l = s["ledger"]
ok = rc == 0 and l["reconciles"] and s["status"] == "interrupted" and os.path.exists(os.path.join(d, "checkpoint", "state.json"))
print(f"[soak] status {s['status']}, step {s['global_step']}, updates {s['updates']}, final eval {s['final_eval_return']}")
print(f"[soak] ledger: raw {l['raw']} = in place {l['delivered_in_place']} + shifted {l['delivered_shifted']} "
      f"+ discarded {l['discarded_by_mitigation']} + dropped {l['dropped']}: {'reconciles' if l['reconciles'] else 'DOES NOT RECONCILE'}")
print(f"[soak] {'healthy' if ok else 'FAILED'}")
sys.exit(0 if ok else 1)
PY
