#!/usr/bin/env bash
# Continue the default model's training run (lite, M23D) for MINUTES of wall clock, on a machine that
# may have nothing but this repository: build synth-v1-600 if it is missing (from synth-v1z's, synth-v1y's,
# synth-v1x's or synth-v1w's scenes when such a build is there, else from nothing), restore runs/lite-m23d-600
# from the carried state (checkpoints/README.md) or, the first time, start it from lite-m23d-z's carried weights;
# train; then write the state and the records back into the repository (checkpoints/, docs/training/lite-m23d-600/).
# Usage: bash scripts/continue_training.sh MINUTES   (after scripts/setup.sh)
set -euo pipefail
cd "$(dirname "$0")/.."
minutes=${1:?usage: continue_training.sh MINUTES}
run=runs/lite-m23d-600
records=docs/training/lite-m23d-600
carried=checkpoints/lite-m23d-600-last.pt
init=checkpoints/lite-m23d-z-last.pt   # lite-m23d-z at 28,728 own steps (149,624 in all) on synth-v1z: this run's start
data=datasets/synth-v1-600/metadata
source .venv/bin/activate

if [ ! -f "$data/train.pkl" ]; then
  reuse=()
  for prev in synth-v1z synth-v1y synth-v1x synth-v1w; do  # the widest earlier build: its scenes are linked, not rendered
    if [ -f "datasets/$prev/$prev.json" ]; then reuse=(--reuse "datasets/$prev"); break; fi
  done
  m23d data synth-v1 datasets/synth-v1-600 --recipe synth-v1-600 "${reuse[@]}" --quiet
fi
start=(--resume "$run")
if [ ! -f "$run/last.pt" ]; then
  mkdir -p "$run"
  if [ -f "$carried" ]; then
    cp "$carried" "$run/last.pt"
    zcat "$records/train_log.jsonl.gz" > "$run/train_log.jsonl"
    cp "$records/val_log.jsonl" "$run/val_log.jsonl"
    echo "restored $run from $carried"
  else  # the first session of this run: a fresh optimiser and schedule at lr 3e-5, the rest as lite-m23d-z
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
