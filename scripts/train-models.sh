#!/usr/bin/env bash
# Regenerates the shipped weights under models/ (see models/README.md), and measures them.
# Deterministic: fixed seeds, fixed step counts, fixed thread and shard counts.
#   scripts/train-models.sh            # every model, then the tables
#   scripts/train-models.sh fig2       # one or more of fig2, fig2-optimal, fig4a, fig4b, cavity,
#                                      # cavity-gru, cavity-rnn, tables
# Resumable: every dataset and training run leaves a stamp under $DATA/done (its command line
# and the hashes of the folders it reads), and a command whose stamp matches is skipped, so an
# interrupted run (a whole one takes hours on two cores) goes on where it stopped when started
# again. Each finished command's wall time is appended to $DATA/times.tsv.
# `tables` runs the measurements that models/README.md, docs/results.md and the README quote,
# all on the weights under models/ at that moment, into $DATA/tables (one folder per table:
# the command's output, eval.json and the plots; MANIFEST: the commit and the weights' hashes).
# QLOOP overrides the command (default: cargo run --release --quiet --).
set -euo pipefail
cd "$(dirname "$0")/.."
QLOOP=${QLOOP:-"cargo run --release --quiet --"}
DATA=${DATA:-runs/model-data}

# The hashes of the checkpoints and datasets among the arguments (a folder holding
# model.safetensors or metadata.json; not the output, -o), so that a stamp goes stale when what
# it read changed.
inputs() {
  local a prev=
  for a in "$@"; do
    if [[ $prev == -o ]]; then
      prev=$a
      continue
    fi
    prev=$a
    if [[ -f $a/model.safetensors ]]; then
      sha256sum "$a/model.safetensors"
    elif [[ -f $a/metadata.json ]]; then
      sha256sum "$a/metadata.json"
    fi
  done
}
# once NAME ARGS...: runs `qloop ARGS...` unless the stamp $DATA/done/NAME records the same
# arguments and inputs (a run of them that finished). EXTRA_INPUTS: more text the stamp must
# match; LOG: a file for the command's output (written when it finishes).
once() {
  local stamp=$DATA/done/$1
  shift
  local want
  want=$(
    printf '%s\n' "$*"
    inputs "$@"
    printf '%s\n' "${EXTRA_INPUTS:-}"
  )
  if [[ -f $stamp && $(<"$stamp") == "$want" ]]; then
    echo "train-models: done before, skipped: qloop $*" >&2
    return
  fi
  local t0=$SECONDS
  if [[ -n ${LOG:-} ]]; then
    $QLOOP "$@" 2>&1 | tee "$LOG.part"
    mv "$LOG.part" "$LOG"
  else
    $QLOOP "$@"
  fi
  mkdir -p "$DATA/done"
  printf '%s' "$want" >"$stamp"
  printf '%s\t%ss\tqloop %s\n' "$(date -u +%FT%TZ)" $((SECONDS - t0)) "$*" >>"$DATA/times.tsv"
}
# The stamp name of an output folder.
key() { echo "${1//\//_}"; }

model() { # name, training steps, init (a checkpoint or "-"), readout, dataset flags...
  local name=$1 steps=$2 init=$3 readout=$4
  shift 4
  local from=()
  [[ $init == - ]] || from=(--init-from "$init")
  local out=${OUT:-models/qubit-$name}
  once "$(key "$DATA/$name")" dataset -o "$DATA/$name" --trajectories 8000 "$@"
  once "$(key "$out")" train --data "$DATA/$name" -o "$out" --max-steps "$steps" --seed 0 \
    --readout "$readout" "${from[@]}"
}
# The first stage of qubit-fig2 (3000 steps), from which the other qubit models and the cavity
# transformer were fine-tuned; the shipped qubit-fig2 continues it.
FIG2_1=$DATA/stages/fig2-1
fig2_stage1() { OUT=$FIG2_1 model fig2 3000 - argmax --seed 1; }

sel=("$@")
known=" fig2 fig2-optimal fig4a fig4b cavity cavity-gru cavity-rnn tables "
for s in "${sel[@]}"; do
  [[ $known == *" $s "* ]] || { echo "train-models: unknown target '$s' (one of:$known)" >&2; exit 2; }
done
pick() { [[ ${#sel[@]} -eq 0 ]] || [[ " ${sel[*]} " == *" $1 "* ]]; }

# Fig. 2: eta = 0.7, eps = 0, target (|0> + i|1>)/sqrt2. Two stages on the same data: 3000
# steps from a seeded initialisation, then 3000 more (a fresh optimiser, batch-order seed 1,
# the batch in two gradient shards). The greedy imitators (qubit-fig2, fig4a, fig4b) read their
# control as the softmax mean (--readout mean): greedy's control is continuous, and the mean
# passes greedy on both objectives where the argmax bin trails it (docs/results.md).
if pick fig2; then
  fig2_stage1
  once models_qubit-fig2 train --data "$DATA/fig2" -o models/qubit-fig2 --init-from "$FIG2_1" --max-steps 3000 \
    --seed 1 --shards 2 --readout mean
fi
# Fig. 2 with the dynamic-programming optimum of the time-averaged fidelity as the teacher,
# fine-tuned from the first stage of qubit-fig2 (same inputs, other labels), in two stages on
# the same data: 1500 steps (seed 0, one thread), then 1500 more (batch-order seed 1, a fresh
# optimiser, two gradient shards), read by the softmax mean.
if pick fig2-optimal; then
  fig2_stage1
  OUT=$DATA/stages/fig2-optimal-1 model fig2-optimal 1500 "$FIG2_1" argmax --seed 1 --teacher optimal
  once models_qubit-fig2-optimal train --data "$DATA/fig2-optimal" -o models/qubit-fig2-optimal \
    --init-from "$DATA/stages/fig2-optimal-1" --max-steps 1500 --seed 1 --shards 2 --readout mean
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
  once "$(key "$DATA/cavity")" dataset --model qubit-cavity -o "$DATA/cavity" --trajectories 2000 --seed 1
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
    once "$(key "$dest")" train --data "$DATA/cavity" -o "$dest" --seed "$seed" --max-steps "$steps" \
      --record-only --readout mean ${from:+--init-from "$from"} "$@"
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
  once "$(key "$DATA/cavity-whole")" dataset --model qubit-cavity -o "$DATA/cavity-whole" \
    --trajectories 2000 --seed 1 --teacher greedy=hold:10+whole
  once "$(key "$DATA/stages/cavity-whole")" train --data "$DATA/cavity-whole" -o "$DATA/stages/cavity-whole" --init-from "$DATA/stages/cavity-greedy" \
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
# Whether each model this run wrote has the same weights as the commit's (training is
# deterministic, so it should: a difference means the recipe above is not what made them).
for dir in models/*/; do
  name=$(basename "$dir")
  pick "${name#qubit-}" || continue
  if ! git cat-file -e "HEAD:models/$name/model.safetensors" 2>/dev/null; then
    echo "train-models: $name is new (not in the commit)" >&2
  elif [[ $(git show "HEAD:models/$name/model.safetensors" | sha256sum) == $(sha256sum <"$dir/model.safetensors") ]]; then
    echo "train-models: $name: the same weights as the commit's, bit for bit" >&2
  else
    echo "train-models: $name: weights differ from the commit's" >&2
  fi
done
# The tables: on the weights under models/ as they are now (the binary embeds them, so cargo
# rebuilds it first), each into its own folder of $DATA/tables, stamped with the weights' hashes.
if pick tables; then
  TABLES=$DATA/tables
  mkdir -p "$TABLES"/{qubit,cavity,ising,optimal}
  weights=$(sha256sum models/*/model.safetensors)
  export EXTRA_INPUTS=$weights
  # Every qubit scenario: the shipped transformers, greedy, PaQS, random, zero and the
  # references optimal, optimal=final and park, 1000 held-out episodes each.
  LOG=$TABLES/qubit/out.txt once tables_qubit eval --out "$TABLES/qubit"
  # The optimum's grid convergence on Fig. 2 (the time-averaged fidelity).
  LOG=$TABLES/optimal/out.txt once tables_optimal optimal --scenario fig2
  # The cavity: the three networks, their teachers, random and zero, paired to the transformer.
  LOG=$TABLES/cavity/out.txt once tables_cavity eval --scenario cavity --out "$TABLES/cavity" --timing-episodes 0 \
    --policy transformer,gru,rnn,greedy,greedy=hold:10,greedy=hold:10+whole,random,zero --paired-with transformer
  # Table II: the decision transformer, trained in the measurement, against the linear sweep
  # and the best of 64 random strings (26 minutes on two cores, alone).
  LOG=$TABLES/ising/out.txt once tables_ising eval --model ising --out "$TABLES/ising"
  {
    echo "commit $(git rev-parse HEAD)$(git diff --quiet -- models || echo ' (models/ changed since)')"
    echo "measured $(date -u +%FT%TZ)"
    echo "$weights"
  } >"$TABLES/MANIFEST"
  echo "train-models: the tables are in $TABLES (MANIFEST: the commit and the weights)" >&2
fi
