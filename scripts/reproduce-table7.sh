#!/usr/bin/env bash
# Reproduces the paper's Table 7 for CartPole (original and correct physics) and Acrobot, under the
# paper's protocol: per held-out target, random source sets drawn from the shipped pool (the target's
# own instance never among them), every method on every set and seed, scored at the paper's budgets.
#
#   scripts/reproduce-table7.sh            # the README's tables: 16 targets x 2 sets x 2 seeds per env
#   scripts/reproduce-table7.sh --quick    # every step at a tiny budget, own tiny pools (a few minutes)
#
# Resumable: a rerun skips finished runs. RUNS (default results/table7, the committed runs behind the
# README: a clone then only trains what is missing) holds the run folders; RUNS=runs/table7 trains
# every run again, to check ours. SETS=3 SEEDS=1,2,3 for the paper's 3 x 3; JOBS (default 2) in parallel.
set -euo pipefail
cd "$(dirname "$0")/.."
M=${MULTIPOLAR:-$([ -x .venv/bin/multipolar ] && echo .venv/bin/multipolar || echo multipolar)}
JOBS=${JOBS:-2}
METHODS=mlp,rpl,a2t,multipolar

report() {  # the paper's layout, then the paired differences to mlp and to rpl
  local runs=$1
  $M report "$runs" --format paper
  $M report "$runs" --paired mlp --format markdown
  $M report "$runs" --paired rpl --format markdown
}

if [ "${1:-}" = "--quick" ]; then
  RUNS=${RUNS:-$(mktemp -d -t table7-quick.XXXXXX)}
  ZOO="$RUNS/zoo"
  TINY=(--set n_envs=2 --set n_steps=64 --set batch_size=64 --set n_epochs=2)
  start=$(date +%s)
  for spec in cartpole:original cartpole:correct acrobot:correct; do
    env=${spec%%:*} physics=${spec##*:}
    file="$RUNS/$env-$physics.json"
    $M sample-envs "$env" -n 6 --seed 0 --physics "$physics" -o "$file"
    $M train-source --instances "$file" --ids 0-3 --seeds 1 --timesteps 1024 --zoo "$ZOO" -j "$JOBS" "${TINY[@]}"
    $M sweep --instances "$file" --targets 4,5 --methods "$METHODS" --k 2 --source-sets 1 --seeds 1 \
      --timesteps 1024 --zoo "$ZOO" --runs "$RUNS/runs/$env-$physics" -j "$JOBS" "${TINY[@]}"
  done
  report "$RUNS/runs"
  echo "quick reproduction: every step ran in $(( $(date +%s) - start )) s; runs in $RUNS/runs" >&2
  exit 0
fi

RUNS=${RUNS:-results/table7}
SETS=${SETS:-2}
SEEDS=${SEEDS:-1,2}
start=$(date +%s)
# (a) CartPole under the original code's physics: its own pool of 8 sources (zoo/cartpole-original-*)
$M sweep --instances zoo/instances/cartpole-original.json --targets 8-23 --methods "$METHODS" --k 4 \
  --source-sets "$SETS" --seeds "$SEEDS" --timesteps 100000 --runs "$RUNS/cartpole-original" -j "$JOBS"
# (b) CartPole with the masses and the pole length reaching the dynamics (this tool's default)
$M sweep --instances zoo/instances/cartpole.json --targets 8-23 --methods "$METHODS" --k 4 \
  --source-sets "$SETS" --seeds "$SEEDS" --timesteps 100000 --runs "$RUNS/cartpole" -j "$JOBS"
# (c) Acrobot
$M sweep --instances zoo/instances/acrobot.json --targets 8-23 --methods "$METHODS" --k 4 \
  --source-sets "$SETS" --seeds "$SEEDS" --timesteps 200000 --runs "$RUNS/acrobot" -j "$JOBS"
report "$RUNS"
echo "reproduction: $(( $(date +%s) - start )) s of wall time" >&2
