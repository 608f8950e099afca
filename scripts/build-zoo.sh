#!/usr/bin/env bash
# Rebuilds the shipped zoo exactly as it was produced: instance files, then the sources with the
# paper's presets and budgets (reference-facts section 1). Usage: scripts/build-zoo.sh [family...]
set -euo pipefail
cd "$(dirname "$0")/.."
M=${MULTIPOLAR:-multipolar}
families=("$@")
[ ${#families[@]} -gt 0 ] || families=(cartpole acrobot)
for f in "${families[@]}"; do
  case "$f" in
    cartpole)
      $M sample-envs cartpole -n 16 --seed 0 -o zoo/instances/cartpole.json
      $M train-source --instances zoo/instances/cartpole.json --ids 0-7 --seeds 1 --timesteps 100000 --zoo zoo -j 2 --overwrite ;;
    acrobot)
      $M sample-envs acrobot -n 16 --seed 0 -o zoo/instances/acrobot.json
      $M train-source --instances zoo/instances/acrobot.json --ids 0-7 --seeds 1 --timesteps 200000 --zoo zoo -j 2 --overwrite ;;
    *) echo "unknown family $f" >&2; exit 2 ;;
  esac
done
