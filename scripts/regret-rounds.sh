#!/usr/bin/env bash
# On-policy fine-tuning of a qubit transformer on the time-averaged fidelity (the regret loss
# against the dynamic-programming optimum, docs/physics.md "What the learned policies see"):
# each round lets the current network drive fresh episodes (`qloop dataset --driver`), trains
# it on them, and evaluates it on held-out noise. The experiment of docs/results.md, "Fine-tuning
# on the time-averaged fidelity".
#   scripts/regret-rounds.sh NAME INIT ROUNDS [qloop train flags...]
# e.g. scripts/regret-rounds.sh anchored models/qubit-fig2-optimal 4 \
#        --cross-entropy-weight 0 --regret-weight 1 --anchor-weight 0.01 --own-tokens 2 --lr 3e-4
# TRAJ (episodes per round, default 4000) and STEPS (optimiser steps per round, default 200)
# set the sizes; QLOOP overrides the command (default: cargo run --release --quiet --).
set -euo pipefail
cd "$(dirname "$0")/.."
QLOOP=${QLOOP:-"cargo run --release --quiet --"}
DATA=${DATA:-runs/regret}
name=$1 prev=$2 rounds=$3
shift 3
for k in $(seq 1 "$rounds"); do
  $QLOOP dataset -o "$DATA/$name-r$k" --trajectories "${TRAJ:-4000}" --seed $((100 + k)) \
    --teacher optimal --driver transformer --driver-weights "$prev" --json
  $QLOOP train --data "$DATA/$name-r$k" -o "$DATA/stages/$name-r$k" --init-from "$prev" \
    --shards 2 --max-steps "${STEPS:-200}" --seed "$k" --json "$@"
  prev=$DATA/stages/$name-r$k
  $QLOOP eval --scenario fig2,random-init --policy transformer,greedy --weights "$prev" \
    --trajectories 500 --timing-episodes 1 --out "$DATA/eval-$name-r$k" | grep '^transformer' | sed "s/^/round $k: /"
done
