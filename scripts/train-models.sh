#!/usr/bin/env bash
# Regenerates the shipped transformer weights under models/ (see models/README.md).
# Deterministic: fixed seeds, fixed step counts, one training thread.
#   scripts/train-models.sh            # all three models
#   scripts/train-models.sh fig2       # one of fig2, fig4a, fig4b
# QLOOP overrides the command (default: cargo run --release --quiet --).
set -euo pipefail
cd "$(dirname "$0")/.."
QLOOP=${QLOOP:-"cargo run --release --quiet --"}
DATA=${DATA:-runs/model-data}

model() { # name, training steps, init (a checkpoint or "-"), dataset flags...
  local name=$1 steps=$2 init=$3
  shift 3
  local from=()
  [[ $init == - ]] || from=(--init-from "$init")
  $QLOOP dataset -o "$DATA/$name" --trajectories 8000 "$@"
  $QLOOP train --data "$DATA/$name" -o "models/qubit-$name" --max-steps "$steps" --seed 0 "${from[@]}"
}

sel=("$@")
pick() { [[ ${#sel[@]} -eq 0 ]] || [[ " ${sel[*]} " == *" $1 "* ]]; }

# Fig. 2: eta = 0.7, eps = 0, target (|0> + i|1>)/sqrt2.
if pick fig2; then model fig2 3000 - --seed 1; fi
# The Fig. 4 models fine-tune the Fig. 2 model (same qubit, other eta and target): the filter
# it has learnt carries over, so a few hundred steps suffice.
# Fig. 4 (a): eta = 0.8, target sqrt(0.3)|0> + i sqrt(0.7)|1>.
if pick fig4a; then model fig4a 600 models/qubit-fig2 --seed 2 --eta 0.8 --target 0,0.916515138991168,-0.4; fi
# Fig. 4 (b): eta = 0.65, target |0>/sqrt2 + (1+i)/2 |1>.
if pick fig4b; then model fig4b 600 models/qubit-fig2 --seed 3 --eta 0.65 --target 0.7071067811865476,0.7071067811865476,0; fi
