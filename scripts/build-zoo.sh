#!/usr/bin/env bash
# Rebuilds the shipped zoo as it was produced: instance files, then the sources with the paper's
# presets and budgets (reference-facts section 1). Usage: scripts/build-zoo.sh [family...]
# (families: cartpole cartpole-original acrobot lunarlander hopper ant pendulum-swingup).
#
# The instance files come out as shipped, apart from their tool_version and the physics field that
# newer versions write. The sources were trained with multipolar 0.1.0 (the original-physics
# CartPole ones with 0.2.0), before the PPO presets took PPO2's clipped value loss: PPO_AS_SHIPPED
# trains with SB3's unclipped loss, as they were. The same settings are not the same weights on
# another CPU or numerics generation (README, Run folders).
set -euo pipefail
cd "$(dirname "$0")/.."
M=${MULTIPOLAR:-multipolar}
PPO_AS_SHIPPED=(--set value_loss=sb3 --set clip_range_vf=null)
families=("$@")
[ ${#families[@]} -gt 0 ] || families=(cartpole cartpole-original acrobot lunarlander hopper ant pendulum-swingup)
for f in "${families[@]}"; do
  case "$f" in
    cartpole)
      $M sample-envs cartpole -n 24 --seed 0 -o zoo/instances/cartpole.json
      $M train-source --instances zoo/instances/cartpole.json --ids 0-7 --seeds 1 --timesteps 100000 --zoo zoo -j 2 --overwrite "${PPO_AS_SHIPPED[@]}" ;;
    cartpole-original)  # the authors' physics: the same 24 instances, sources named cartpole-original-i*-s1
      $M sample-envs cartpole -n 24 --seed 0 --physics original -o zoo/instances/cartpole-original.json
      $M train-source --instances zoo/instances/cartpole-original.json --ids 0-7 --seeds 1 --timesteps 100000 --zoo zoo -j 2 --overwrite "${PPO_AS_SHIPPED[@]}" ;;
    acrobot)
      $M sample-envs acrobot -n 24 --seed 0 -o zoo/instances/acrobot.json
      $M train-source --instances zoo/instances/acrobot.json --ids 0-7 --seeds 1 --timesteps 200000 --zoo zoo -j 2 --overwrite "${PPO_AS_SHIPPED[@]}" ;;
    lunarlander)  # SAC at ~150 steps/s: 200K of the paper's 500K steps (recorded in each entry's metadata)
      $M sample-envs lunarlander -n 8 --seed 0 -o zoo/instances/lunarlander.json
      $M train-source --instances zoo/instances/lunarlander.json --ids 0-3 --seeds 1 --timesteps 200000 --zoo zoo -j 2 --overwrite ;;
    hopper)  # PPO at ~1,400 steps/s: 1M of the paper's 2M steps (recorded in each entry's metadata)
      $M sample-envs hopper -n 8 --seed 0 -o zoo/instances/hopper.json
      $M train-source --instances zoo/instances/hopper.json --ids 0-3 --seeds 1 --timesteps 1000000 --zoo zoo -j 2 --overwrite "${PPO_AS_SHIPPED[@]}" ;;
    ant)  # PPO at ~800 steps/s: 500K of the paper's 2M steps (recorded in each entry's metadata)
      $M sample-envs ant -n 8 --seed 0 -o zoo/instances/ant.json
      $M train-source --instances zoo/instances/ant.json --ids 0-3 --seeds 1 --timesteps 500000 --zoo zoo -j 2 --overwrite "${PPO_AS_SHIPPED[@]}" ;;
    pendulum-swingup)  # the paper's 2M PPO steps
      $M sample-envs pendulum-swingup -n 8 --seed 0 -o zoo/instances/pendulum-swingup.json
      $M train-source --instances zoo/instances/pendulum-swingup.json --ids 0-3 --seeds 1 --timesteps 2000000 --zoo zoo -j 2 --overwrite "${PPO_AS_SHIPPED[@]}" ;;
    *) echo "unknown family $f" >&2; exit 2 ;;
  esac
done
