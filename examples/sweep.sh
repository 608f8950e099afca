#!/usr/bin/env bash
# Two ways to compare methods on CartPole's held-out targets 8-15 with the shipped zoo.
#
# 1. `transfer` with one fixed source set (cartpole-i0..i3-s1) for every target, MLP vs RPL
#    (the first source) vs A2T vs MULTIPOLAR (K=4), three seeds, 100K steps (~45 min with -j 2).
# 2. The paper's protocol: `sweep` draws random K=4 source sets per target from the zoo (seeded,
#    resumable); add more --source-sets for a wider sample. Both report at 50K and 100K steps.
set -euo pipefail
cd "$(dirname "$0")/.."
M=${MULTIPOLAR:-multipolar}
I=zoo/instances/cartpole.json
$M transfer --instances $I --target 8-15 --method mlp,rpl,a2t,multipolar \
  --sources cartpole-i0-s1,cartpole-i1-s1,cartpole-i2-s1,cartpole-i3-s1 \
  --timesteps 100000 --seed 1,2,3 --runs runs/cartpole -j 2
$M report runs/cartpole --at 50000,100000
$M report runs/cartpole --at 50000,100000 --paired mlp

$M sweep --instances $I --targets 8-15 --methods mlp,rpl,a2t,multipolar --k 4 --source-sets 2 \
  --seeds 1,2,3 --timesteps 100000 --runs runs/cartpole-sweep -j 2
$M report runs/cartpole-sweep --at 50000,100000
