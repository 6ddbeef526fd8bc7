#!/usr/bin/env bash
# Continue the default model's training run (lite, M23D) for MINUTES of wall clock, on a machine that
# may have nothing but this repository: build synth-v1z if it is missing (from synth-v1y's, synth-v1x's or
# synth-v1w's scenes when such a build is there, else from nothing), restore runs/lite-m23d-z from the carried
# state (checkpoints/README.md) or, the first time, start it from lite-m23d-y's carried weights; train; then
# write the state and the records back into the repository (checkpoints/, docs/training/lite-m23d-z/).
# Usage: bash scripts/continue_training.sh MINUTES   (after scripts/setup.sh)
set -euo pipefail
cd "$(dirname "$0")/.."
minutes=${1:?usage: continue_training.sh MINUTES}
run=runs/lite-m23d-z
records=docs/training/lite-m23d-z
carried=checkpoints/lite-m23d-z-last.pt
init=checkpoints/lite-m23d-y-last.pt   # lite-m23d-y at 34,055 own steps (120,896 in all) on synth-v1y: this run's start
data=datasets/synth-v1z/metadata
source .venv/bin/activate

if [ ! -f "$data/train.pkl" ]; then
  reuse=()
  for prev in synth-v1y synth-v1x synth-v1w; do  # the widest earlier build: its scenes are linked, not rendered
    if [ -f "datasets/$prev/$prev.json" ]; then reuse=(--reuse "datasets/$prev"); break; fi
  done
  m23d data synth-v1 datasets/synth-v1z --recipe synth-v1z "${reuse[@]}" --quiet
fi
start=(--resume "$run")
if [ ! -f "$run/last.pt" ]; then
  mkdir -p "$run"
  if [ -f "$carried" ]; then
    cp "$carried" "$run/last.pt"
    zcat "$records/train_log.jsonl.gz" > "$run/train_log.jsonl"
    cp "$records/val_log.jsonl" "$run/val_log.jsonl"
    echo "restored $run from $carried"
  else  # the first session of this run: a fresh optimiser and schedule at lr 3e-5, the rest as lite-m23d-y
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
