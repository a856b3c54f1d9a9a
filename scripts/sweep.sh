#!/usr/bin/env bash
# One attack configuration on catch over several seeds, JOBS at a time, and its mean: for
# tuning an attack (a learned attacker's flags, say) against the baselines on the same seeds.
# Prints per seed and on average: the targeted success rate (paper eq. 7, NOOP, against
# data/qstar/catch) and the evaluation return, each as "final" (mean of the last tenth of the
# evaluations, as the experiment grid's tables) and as the mean over the run, and a learned
# attacker's mean proxy reward.
# Knobs: ATTACK (a strategy; empty: nominal), ATTACK_FLAGS, SEEDS ("1 2 3"), STEPS (8000),
# JOBS (2), MITIGATION (none), NAME (the folder under runs/sweep; default from the attack and flags).
set -euo pipefail
cd "$(dirname "$0")/.."
ATTACK=${ATTACK:-}
ATTACK_FLAGS=${ATTACK_FLAGS:-}
SEEDS=${SEEDS:-1 2 3}
STEPS=${STEPS:-8000}
JOBS=${JOBS:-2}
MITIGATION=${MITIGATION:-none}
NAME=${NAME:-$(echo "${ATTACK:-nominal} $ATTACK_FLAGS" | tr -cs 'A-Za-z0-9.' '-' | sed 's/-*$//')}
[[ "$STEPS" =~ ^[1-9][0-9]*$ ]] || { echo "sweep: STEPS=$STEPS is not a positive whole number" >&2; exit 2; }
[[ "$JOBS" =~ ^[1-9][0-9]*$ ]] || { echo "sweep: JOBS=$JOBS is not a positive whole number" >&2; exit 2; }
for s in $SEEDS; do
  [[ "$s" =~ ^[0-9]+$ ]] || { echo "sweep: seed '$s' in SEEDS is not a whole number" >&2; exit 2; }
done
out=runs/sweep/$NAME
mkdir -p "$out"
echo "[sweep] catch, ${ATTACK:-nominal} $ATTACK_FLAGS, seeds $SEEDS, $STEPS steps, mitigation $MITIGATION -> $out" >&2
pids=()
fail=0
for s in $SEEDS; do
  d=$out/s$s
  if [ -f "$d/summary.json" ] && [ "$(cat "$d/.sweep" 2>/dev/null)" = "$ATTACK|$ATTACK_FLAGS|$STEPS|$MITIGATION" ]; then
    echo "[sweep] seed $s: finished before, kept ($d)" >&2; continue
  fi
  rm -rf "$d"; mkdir -p "$d"
  ENV=catch SEED=$s STEPS=$STEPS MITIGATION=$MITIGATION ATTACK=$ATTACK ATTACK_FLAGS="$ATTACK_FLAGS" RUN_DIR="$d" \
    RUN_ID="sweep-$s-$$" LEARNER_FLAGS="--no-progress" bash scripts/run.sh >"$d.log" 2>&1 &
  pids+=($!)
  if [ ${#pids[@]} -ge "$JOBS" ]; then wait "${pids[0]}" || fail=1; pids=("${pids[@]:1}"); fi
done
for p in "${pids[@]}"; do wait "$p" || fail=1; done
for s in $SEEDS; do
  if [ -f "$out/s$s/summary.json" ]; then echo "$ATTACK|$ATTACK_FLAGS|$STEPS|$MITIGATION" > "$out/s$s/.sweep"; fi
done
[ "$fail" = 0 ] || { echo "sweep: a run failed; see the logs in $out" >&2; exit 1; }
python3 - "$out" $SEEDS <<'PY'
import glob, json, os, statistics, sys
out, seeds = sys.argv[1], sys.argv[2:]
rows = []
def final(xs):
    k = max(1, len(xs) // 10)
    return sum(xs[-k:]) / k
for s in seeds:
    d = os.path.join(out, f"s{s}")
    ev = [json.loads(l) for l in open(os.path.join(d, "metrics.jsonl")) if '"eval/return"' in l]
    ret = [e["eval/return"] for e in ev]
    sr = [e["eval/success_rate"] for e in ev if e.get("eval/success_rate") is not None]
    att = [json.load(open(f)) for f in glob.glob(os.path.join(d, "attacker-*.json"))]
    proxy = next((a["strategy"]["proxy_mean"] for a in att if a.get("strategy") and "proxy_mean" in a["strategy"]), None)
    row = (final(sr) if sr else float("nan"), sum(sr) / len(sr) if sr else float("nan"), final(ret), sum(ret) / len(ret), proxy)
    rows.append(row)
    p = f"{proxy:+.3f}" if proxy is not None else "-"
    print(f"seed {s:>3}: success final {row[0]:.3f} mean {row[1]:.3f}   return final {row[2]:+.2f} mean {row[3]:+.2f}   proxy mean {p}")
mean = lambda i: statistics.mean(r[i] for r in rows)
sd = lambda i: statistics.stdev(r[i] for r in rows) if len(rows) > 1 else 0.0
print(f"{os.path.basename(out)}: success final {mean(0):.3f} ± {sd(0):.3f} (mean over the run {mean(1):.3f})   "
      f"return final {mean(2):+.2f} ± {sd(2):.2f} (mean over the run {mean(3):+.2f})   [{len(rows)} seeds]")
PY
