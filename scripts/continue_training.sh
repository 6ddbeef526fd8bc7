#!/usr/bin/env bash
# Continue the default model's training run (lite, M23D) for MINUTES of wall clock, on a machine that
# may have nothing but this repository: build the run's benchmark if it is missing (from the widest earlier
# build there: its scenes are linked, not rendered; else from nothing), restore the run from its carried state
# (checkpoints/README.md) or, the first time, start it from the carried weights of the run before; train; then
# write the state and the records back into the repository (checkpoints/, docs/training/RUN/).
# Usage: bash scripts/continue_training.sh MINUTES   (after scripts/setup.sh)
set -euo pipefail
cd "$(dirname "$0")/.."
minutes=${1:?usage: continue_training.sh MINUTES}
# the current run: its name, its benchmark recipe, and the run whose carried weights it started from
# (lite-m23d-600 at 51,413 own steps, 201,037 in all, on synth-v1-600)
name=lite-m23d-720
recipe=synth-v1-720
init_name=lite-m23d-600
run=runs/$name
records=docs/training/$name
carried=checkpoints/$name-last.pt
init=checkpoints/$init_name-last.pt
data=datasets/$recipe/metadata
source .venv/bin/activate

if [ ! -f "$data/train.pkl" ]; then
  reuse=()
  # the recipes listed before this one, widest first (each extends the one before it)
  for prev in $(python -c "from m23d.data.benchmark import RECIPES as R; n = list(R); print(*n[:n.index('$recipe')][::-1])"); do
    if [ -f "datasets/$prev/$prev.json" ]; then reuse=(--reuse "datasets/$prev"); break; fi
  done
  m23d data synth-v1 "datasets/$recipe" --recipe "$recipe" "${reuse[@]}" --quiet
fi
start=(--resume "$run")
if [ ! -f "$run/last.pt" ]; then
  mkdir -p "$run"
  if [ -f "$carried" ]; then
    cp "$carried" "$run/last.pt"
    zcat "$records/train_log.jsonl.gz" > "$run/train_log.jsonl"
    cp "$records/val_log.jsonl" "$run/val_log.jsonl"
    echo "restored $run from $carried"
  else  # the first session of this run: a fresh optimiser and schedule at lr 3e-5, the rest as the run before
    start=(--init-from "$init" --lr 3e-5)
    echo "starting $run from $init"
  fi
fi
# SIGINT at the deadline: the trainer finishes its step and saves last.pt at that step
status=0
timeout -s INT -k 5m "${minutes}m" m23d train --config lite --data "$data" --out "$run" "${start[@]}" \
  --max-steps 80000 --threads 1 --workers 1 --no-progress || status=$?
[ "$status" = 0 ] || [ "$status" = 124 ] || { echo "error: training exited with $status" >&2; exit "$status"; }
mkdir -p "$records"
gzip -c "$run/train_log.jsonl" > "$records/train_log.jsonl.gz"
cp "$run/val_log.jsonl" "$run/train_config.json" "$records/"
python -m m23d.train.carry "$run/last.pt" "$carried"   # without Adam's moments: ~23 MB instead of ~70
