#!/usr/bin/env bash
# Nominal training on catch against each attack that needs no learning, one seed, and a
# short report: final and mean evaluation return, and the reward ledger of each run.
# Knobs: SEED (1), STEPS (12000), MITIGATION (none), ATTACKS ("random fixed-delay shift-random").
set -euo pipefail
cd "$(dirname "$0")/.."
SEED=${SEED:-1}
STEPS=${STEPS:-12000}
MITIGATION=${MITIGATION:-none}
ATTACKS=${ATTACKS:-random fixed-delay shift-random}
out=${OUT:-runs/attack-demo__s${SEED}__$(date +%s)}
mkdir -p "$out"
for a in nominal $ATTACKS; do
  attack=""; [ "$a" = nominal ] || attack=$a
  echo "[attack-demo] catch seed $SEED, $STEPS steps, mitigation $MITIGATION, attack ${attack:-none}" >&2
  ENV=catch SEED=$SEED STEPS=$STEPS MITIGATION=$MITIGATION ATTACK=$attack RUN_DIR="$out/$a" \
    RUN_ID="demo-$a-$$" LEARNER_FLAGS="--no-progress" bash scripts/run.sh 2>"$out/$a.log" \
    || { echo "attack-demo: the $a run failed; see $out/$a.log" >&2; exit 1; }
done
python3 - "$out" nominal $ATTACKS <<'PY'
import json, sys, os
out, names = sys.argv[1], sys.argv[2:]
print(f"\ncatch, seed {json.load(open(os.path.join(out, names[0], 'summary.json')))['seed']}: evaluation return (10 games after every training game)")
print(f"{'attack':14} {'final':>6} {'mean':>6} {'last 20%':>8} {'in place':>9} {'shifted':>8} {'discarded':>9} {'dropped':>8} {'mean shift':>10}")
for n in names:
    s = json.load(open(os.path.join(out, n, "summary.json")))
    ev = [json.loads(l)["eval/return"] for l in open(os.path.join(out, n, "metrics.jsonl")) if '"eval/return"' in l]
    tail = ev[int(len(ev) * 0.8):]
    l = s["ledger"]
    print(f"{n:14} {s['final_eval_return']:>6.2f} {sum(ev)/len(ev):>6.2f} {sum(tail)/len(tail):>8.2f} "
          f"{l['delivered_in_place']:>9} {l['delivered_shifted']:>8} {l['discarded_by_mitigation']:>9} {l['dropped']:>8} {l['shift_mean']:>10.2f}")
print(f"\nrun folders: {out}")
PY
