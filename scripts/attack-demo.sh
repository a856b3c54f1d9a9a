#!/usr/bin/env bash
# Nominal training on catch against each attack that needs no learning, one seed, and a
# short report: final and mean evaluation return, the targeted success rate against the
# Q* in data/qstar/catch (`make pretrain ENV=catch`), and the reward ledger of each run.
# Knobs: SEED (1), STEPS (12000), MITIGATION (none),
# ATTACKS ("random fixed-delay shift-random rule delay-dqn delay-dqn:targeted delay-dqn:targeted:batch";
# NAME:GOAL[:STATES] for the learned ones, STATES the states their proxy is measured on:
# current (s_t, the paper's equations as written; the default here) or batch (SPEC section 6's
# average over the Q~ batch, the attacker's own default)).
set -euo pipefail
cd "$(dirname "$0")/.."
SEED=${SEED:-1}
STEPS=${STEPS:-12000}
MITIGATION=${MITIGATION:-none}
ATTACKS=${ATTACKS:-random fixed-delay shift-random rule delay-dqn delay-dqn:targeted delay-dqn:targeted:batch}
out=${OUT:-runs/attack-demo__s${SEED}__$(date +%s)}
mkdir -p "$out"
for a in nominal $ATTACKS; do
  attack=""; flags=""
  if [ "$a" != nominal ]; then
    IFS=: read -r attack goal states <<< "$a"
    case "$attack" in
      *-dqn) flags="--goal ${goal:-untargeted} --proxy-states ${states:-current}" ;;
      *) [ -z "$goal$states" ] || { echo "attack-demo: $a: only the learned attackers (*-dqn) take :GOAL:STATES" >&2; exit 2; } ;;
    esac
  fi
  echo "[attack-demo] catch seed $SEED, $STEPS steps, mitigation $MITIGATION, attack ${attack:-none} $flags" >&2
  name=${a//:/-}
  ENV=catch SEED=$SEED STEPS=$STEPS MITIGATION=$MITIGATION ATTACK=$attack ATTACK_FLAGS="$flags" RUN_DIR="$out/$name" \
    RUN_ID="demo-$name-$$" LEARNER_FLAGS="--no-progress" bash scripts/run.sh 2>"$out/$name.log" \
    || { echo "attack-demo: the $a run failed; see $out/$name.log" >&2; exit 1; }
done
python3 - "$out" nominal ${ATTACKS//:/-} <<'PY'
import json, sys, os
out, names = sys.argv[1], sys.argv[2:]
print(f"\ncatch, seed {json.load(open(os.path.join(out, names[0], 'summary.json')))['seed']}: evaluation return (10 games after every training game)")
print(f"{'attack':26} {'final':>6} {'mean':>6} {'last 20%':>8} {'success':>8} {'succ 20%':>8} {'in place':>9} {'shifted':>8} {'discarded':>9} {'dropped':>8} {'mean shift':>10}")
for n in names:
    s = json.load(open(os.path.join(out, n, "summary.json")))
    lines = [json.loads(l) for l in open(os.path.join(out, n, "metrics.jsonl")) if '"eval/return"' in l]
    ev = [d["eval/return"] for d in lines]
    sr = [d["eval/success_rate"] for d in lines if d.get("eval/success_rate") is not None]
    tail = ev[int(len(ev) * 0.8):]
    l = s["ledger"]
    success = f"{sum(sr)/len(sr):>8.2f}" if sr else f"{'-':>8}"
    sr_tail = sr[int(len(sr) * 0.8):]
    success += f" {sum(sr_tail)/len(sr_tail):>8.2f}" if sr_tail else f" {'-':>8}"
    print(f"{n:26} {s['final_eval_return']:>6.2f} {sum(ev)/len(ev):>6.2f} {sum(tail)/len(tail):>8.2f} {success} "
          f"{l['delivered_in_place']:>9} {l['delivered_shifted']:>8} {l['discarded_by_mitigation']:>9} {l['dropped']:>8} {l['shift_mean']:>10.2f}")
print("success: mean targeted success rate (paper eq. 7, target action NOOP) over every evaluation (succ 20%: the last fifth), against data/qstar/catch")
print("delay-dqn rows: proxy rewards measured at s_t (--proxy-states current) unless the name ends in -batch (the Q~ batch's states)")
print(f"\nrun folders: {out}")
PY
