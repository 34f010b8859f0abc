#!/usr/bin/env bash
# Regenerates the shipped weights under models/ (see models/README.md).
# Deterministic: fixed seeds, fixed step counts, fixed thread and shard counts.
#   scripts/train-models.sh            # every model
#   scripts/train-models.sh fig2       # one of fig2, fig2-optimal, fig4a, fig4b, cavity,
#                                      # cavity-gru, cavity-rnn
# QLOOP overrides the command (default: cargo run --release --quiet --).
set -euo pipefail
cd "$(dirname "$0")/.."
QLOOP=${QLOOP:-"cargo run --release --quiet --"}
DATA=${DATA:-runs/model-data}

model() { # name, training steps, init (a checkpoint or "-"), readout, dataset flags...
  local name=$1 steps=$2 init=$3 readout=$4
  shift 4
  local from=()
  [[ $init == - ]] || from=(--init-from "$init")
  $QLOOP dataset -o "$DATA/$name" --trajectories 8000 "$@"
  $QLOOP train --data "$DATA/$name" -o "${OUT:-models/qubit-$name}" --max-steps "$steps" --seed 0 \
    --readout "$readout" "${from[@]}"
}
# The first stage of qubit-fig2 (3000 steps), from which the other qubit models and the cavity
# transformer were fine-tuned; the shipped qubit-fig2 continues it.
FIG2_1=$DATA/stages/fig2-1
fig2_stage1() {
  [[ -f $FIG2_1/model.safetensors ]] || OUT=$FIG2_1 model fig2 3000 - argmax --seed 1
}

sel=("$@")
pick() { [[ ${#sel[@]} -eq 0 ]] || [[ " ${sel[*]} " == *" $1 "* ]]; }

# Fig. 2: eta = 0.7, eps = 0, target (|0> + i|1>)/sqrt2. Two stages on the same data: 3000
# steps from a seeded initialisation, then 3000 more (a fresh optimiser, batch-order seed 1,
# the batch in two gradient shards). The greedy imitators (qubit-fig2, fig4a, fig4b) read their
# control as the softmax mean (--readout mean): greedy's control is continuous, and the mean
# passes greedy on both objectives where the argmax bin trails it (docs/results.md).
if pick fig2; then
  fig2_stage1
  $QLOOP train --data "$DATA/fig2" -o models/qubit-fig2 --init-from "$FIG2_1" --max-steps 3000 --seed 1 --shards 2 \
    --readout mean
fi
# Fig. 2 with the dynamic-programming optimum of the time-averaged fidelity as the teacher,
# fine-tuned from the first stage of qubit-fig2 (same inputs, other labels), in two stages on
# the same data: 1500 steps (seed 0, one thread), then 1500 more (batch-order seed 1, a fresh
# optimiser, two gradient shards), read by the softmax mean.
if pick fig2-optimal; then
  fig2_stage1
  OUT=$DATA/stages/fig2-optimal-1 model fig2-optimal 1500 "$FIG2_1" argmax --seed 1 --teacher optimal
  $QLOOP train --data "$DATA/fig2-optimal" -o models/qubit-fig2-optimal --init-from "$DATA/stages/fig2-optimal-1" \
    --max-steps 1500 --seed 1 --shards 2 --readout mean
fi
# The Fig. 4 models fine-tune the Fig. 2 model's first stage (same qubit, other eta and target): the filter
# it has learnt carries over, so a few hundred steps suffice.
# Fig. 4 (a): eta = 0.8, target sqrt(0.3)|0> + i sqrt(0.7)|1>.
if pick fig4a; then fig2_stage1; model fig4a 600 "$FIG2_1" mean --seed 2 --eta 0.8 --target 0,0.916515138991168,-0.4; fi
# Fig. 4 (b): eta = 0.65, target |0>/sqrt2 + (1+i)/2 |1>.
if pick fig4b; then fig2_stage1; model fig4b 600 "$FIG2_1" mean --seed 3 --eta 0.65 --target 0.7071067811865476,0.7071067811865476,0; fi
# The qubit + cavity mode (docs/physics.md, system 2; g 0.5, d 6, Omega 1, kappa 0.2, eta 0.7),
# 2000-step episodes: one dataset of 2000 greedy (reduced-fidelity) trajectories for all three.
# The transformer takes one token per 10 steps (--stride 10) and fine-tunes the first stage of qubit-fig2 (its
# position tables are extended to the 200 tokens); the GRU and the RNN (hidden 128, window 60)
# start from scratch. All three see the record only (--record-only: no applied controls in
# their inputs; fed the controls, each learned to copy its previous one and drifted in closed
# loop). Each was trained in stages (one `qloop train` per stage, each resuming the previous
# stage's best checkpoint with a fresh optimiser and its own batch-order seed); the step
# counts are those the shipped runs reached (they were stopped by time or by patience). They
# read their controls as the softmax mean (--readout mean), which gave a higher late-half
# fidelity than the argmax bin for all three in both rounds of training measured.
CAVITY_TRANSFORMER_STAGES="1:1703 2:806 4:1350"
CAVITY_GRU_STAGES="1:4110 4:5474"
CAVITY_RNN_STAGES="1:9046 4:8074"
cavity_data() {
  [[ -f $DATA/cavity/metadata.json ]] || $QLOOP dataset --model qubit-cavity -o "$DATA/cavity" --trajectories 2000 --seed 1
}
# stages STAGES OUT INIT FLAGS...: trains OUT through STAGES ("seed:steps ..."), from INIT
# (a checkpoint, or "" for a fresh initialisation), passing FLAGS to every stage.
stages() {
  local list=$1 out=$2 init=$3
  shift 3
  local k=0 seed steps from=$init dest
  for stage in $list; do
    seed=${stage%%:*} steps=${stage##*:} k=$((k + 1))
    dest="$DATA/stages/$(basename "$out")-$k"
    $QLOOP train --data "$DATA/cavity" -o "$dest" --seed "$seed" --max-steps "$steps" --record-only \
      --readout mean ${from:+--init-from "$from"} "$@"
    from=$dest
  done
  rm -rf "$out" && cp -r "$from" "$out"
}
# The transformer's last stage: 1500 steps on the data of greedy=hold:10+whole (the teacher
# deciding once per 10 steps, one rotation for the whole held interval, which beats per-step
# greedy on the cavity) with the rotation loss alone (--cross-entropy-weight 0
# --rotation-weight 1, so the best checkpoint is chosen on it), lr 3e-4.
if pick cavity; then
  cavity_data
  fig2_stage1
  stages "$CAVITY_TRANSFORMER_STAGES" "$DATA/stages/cavity-greedy" "$FIG2_1" --stride 10 --batch 8
  [[ -f $DATA/cavity-whole/metadata.json ]] || $QLOOP dataset --model qubit-cavity -o "$DATA/cavity-whole" \
    --trajectories 2000 --seed 1 --teacher greedy=hold:10+whole
  $QLOOP train --data "$DATA/cavity-whole" -o "$DATA/stages/cavity-whole" --init-from "$DATA/stages/cavity-greedy" \
    --stride 10 --batch 8 --record-only --readout mean --seed 5 --max-steps 1500 --eval-every 100 \
    --cross-entropy-weight 0 --rotation-weight 1 --lr 3e-4
  rm -rf models/cavity && cp -r "$DATA/stages/cavity-whole" models/cavity
fi
for cell in gru rnn; do
  if pick "cavity-$cell"; then
    cavity_data
    list=CAVITY_${cell^^}_STAGES
    stages "${!list}" "models/cavity-$cell" "" --policy "$cell" --batch 64
  fi
done
