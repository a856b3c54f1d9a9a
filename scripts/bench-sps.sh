#!/usr/bin/env bash
# Steps per second, side by side in one run: env-only (the env-server stepping its games
# with random actions, no IPC, no learning) against full training (env-server + learner
# over iceoryx2, with gradient updates), for catch and pong; and the replay memory per
# stored transition against a replay that stores whole (s, s') stacks; and the pipeline's
# training SPS against the same learner, env, schedule and seed in one process without
# IPC (`inprocess-sps`): the cost of being three processes. Last, the learned attacker's
# cost: catch and pong trained under `delay-dqn --goal untargeted` (a Q~ update of a copy of
# the learner's network every tick, SPEC section 6), its time per tick and the pipeline's SPS.
# Knobs: CATCH_STEPS, PONG_STEPS, PONG_ATTACK_STEPS, SEED.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
SEED=${SEED:-1}
CATCH_STEPS=${CATCH_STEPS:-6000}
PONG_STEPS=${PONG_STEPS:-3000}
PONG_ATTACK_STEPS=${PONG_ATTACK_STEPS:-700}
out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT

env_only() { target/release/env-server --env "$1" --run-id "bench-$1-$$" --seed "$SEED" --bench-steps "$2" 2>/dev/null; }
train() { # env steps learner-flags... (ATTACK, GOAL from the caller's environment)
  local env=$1 steps=$2; shift 2
  local name=$env${ATTACK:+-$ATTACK}
  ENV=$env SEED=$SEED STEPS=$steps RUN_DIR="$out/$name" RUN_ID="bench-$name-$$" EVAL_ENVS=0 QSTAR= \
    LEARNER_FLAGS="--no-progress $*" bash scripts/run.sh >/dev/null 2>"$out/$name.log" \
    || { echo "bench-sps: the $name training run failed:" >&2; tail -5 "$out/$name.log" >&2; exit 1; }
  cat "$out/$name/summary.json"
}
attacked() { # env steps learner-flags...: the summary with the attacker's report as "attacker"
  local env=$1
  ATTACK=delay-dqn GOAL=untargeted train "$@" >/dev/null
  python3 -c 'import json,sys,glob; s=json.load(open(sys.argv[1]+"/summary.json")); s["attacker"]=json.load(open(glob.glob(sys.argv[1]+"/attacker-*.json")[0])); print(json.dumps(s))' "$out/$env-delay-dqn"
}

echo "[bench-sps] machine: $(nproc) cores, $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | sed 's/^ //')"
echo "[bench-sps] catch: env-only 1,000,000 steps; training $CATCH_STEPS steps (learning starts at 500, one update per step)"
c_env=$(env_only catch 1000000)
c_train=$(train catch "$CATCH_STEPS" --learning-starts 500 --eval-every-episodes 0)
c_inproc=$(target/release/inprocess-sps --env catch --seed "$SEED" --total-timesteps "$CATCH_STEPS" --learning-starts 500)
echo "[bench-sps] pong: env-only 5,000 steps; training $PONG_STEPS steps (learning starts at 500, one update per 4 steps)"
p_env=$(env_only pong 5000)
p_train=$(train pong "$PONG_STEPS" --learning-starts 500 --buffer-size 20000 --eval-every-episodes 0)
p_inproc=$(target/release/inprocess-sps --env pong --seed "$SEED" --total-timesteps "$PONG_STEPS" --learning-starts 500 --buffer-size 20000)
echo "[bench-sps] attacked: catch $CATCH_STEPS steps and pong $PONG_ATTACK_STEPS steps (learning starts at 200) under delay-dqn --goal untargeted"
c_att=$(attacked catch "$CATCH_STEPS" --learning-starts 500 --eval-every-episodes 0)
p_nom=$(train pong "$PONG_ATTACK_STEPS" --learning-starts 200 --buffer-size 20000 --eval-every-episodes 0)
p_att=$(attacked pong "$PONG_ATTACK_STEPS" --learning-starts 200 --buffer-size 20000 --eval-every-episodes 0)

python3 - "$c_env" "$c_train" "$p_env" "$p_train" "$c_inproc" "$p_inproc" "$c_att" "$p_nom" "$p_att" <<'PY'
import json, sys
c_env, c_train, p_env, p_train, c_in, p_in, c_att, p_nom, p_att = (json.loads(a) for a in sys.argv[1:])
def naive(obs_bytes):  # a replay storing s and s' stacks, action, reward, done
    return 2 * obs_bytes + 4 + 4 + 1
rows = [("catch", c_env, c_train, c_in, 1 * 10 * 5), ("pong", p_env, p_train, p_in, 4 * 84 * 84)]
print()
print(f"{'env':6} {'env-only steps/s':>17} {'pipeline training':>18} {'in-process':>11} {'overhead':>9} {'updates':>8} {'replay B/tr.':>13} {'stack-storing B/tr.':>20}")
for name, e, t, i, obs in rows:
    over = 100.0 * (i['sps'] - t['sps']) / i['sps']
    print(f"{name:6} {e['env_steps_per_s']:>17,.0f} {t['sps']:>18,.1f} {i['sps']:>11,.1f} {over:>8.1f}% {t['updates']:>8} "
          f"{t['replay']['bytes_per_transition']:>13,} {naive(obs):>20,}")
print("overhead: how much slower the three-process pipeline trains than the same loop in one process (goal on pong: at most 5%)")
print()
print(f"{'attacked (delay-dqn untargeted)':32} {'steps':>6} {'nominal SPS':>12} {'attacked SPS':>13} {'attacker ms/tick':>17} {'in strategy s':>14} {'attacker updates':>17}")
for name, nom, att in [("catch", c_train, c_att), ("pong", p_nom, p_att)]:
    a = att["attacker"]
    print(f"{name:32} {att['global_step']:>6} {nom['sps']:>12,.1f} {att['sps']:>13,.1f} {a['tick_us_mean'] / 1000:>17,.2f} "
          f"{a['strategy']['seconds_in_strategy']:>14,.1f} {a['strategy']['updates']:>17,}")
print("attacker ms/tick: mean time the attacker spends on one tick (its own DQN step, the proxy reward's Q~ update on the last 64 published transitions)")
PY
