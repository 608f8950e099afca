#!/usr/bin/env bash
# The paper's comparison on CartPole, on the shipped zoo: held-out targets 8-15, three seeds,
# MLP vs RPL vs MULTIPOLAR (K=4), 100K steps each, then the table at 50K and 100K.
set -euo pipefail
M=${MULTIPOLAR:-multipolar}
I=zoo/instances/cartpole.json
$M transfer --instances $I --target 8-15 --method mlp --timesteps 100000 --seed 1,2,3 --runs runs/cartpole -j 2
$M transfer --instances $I --target 8-15 --method rpl --sources cartpole-i2-s1 --timesteps 100000 --seed 1,2,3 --runs runs/cartpole -j 2
$M transfer --instances $I --target 8-15 --method multipolar --sources cartpole-i0-s1,cartpole-i1-s1,cartpole-i2-s1,cartpole-i3-s1 \
  --timesteps 100000 --seed 1,2,3 --runs runs/cartpole -j 2
$M report runs/cartpole --at 50000,100000
