#!/usr/bin/env bash
# Continue the default model's training run (lite, M23D) for MINUTES of wall clock, on a machine that
# may have nothing but this repository: build synth-v1y if it is missing (from synth-v1x's or synth-v1w's
# scenes when such a build is there, else from nothing), restore runs/lite-m23d-y from the carried state
# (checkpoints/README.md) or, the first time, start it from lite-m23d-x's carried weights; train; then write
# the state and the records back into the repository (checkpoints/, docs/training/lite-m23d-y/).
# Usage: bash scripts/continue_training.sh MINUTES   (after scripts/setup.sh)
set -euo pipefail
cd "$(dirname "$0")/.."
minutes=${1:?usage: continue_training.sh MINUTES}
run=runs/lite-m23d-y
records=docs/training/lite-m23d-y
carried=checkpoints/lite-m23d-y-last.pt
init=checkpoints/lite-m23d-x-last.pt   # lite-m23d-x at 86,841 steps on synth-v1x: the weights this run started from
data=datasets/synth-v1y/metadata
source .venv/bin/activate

if [ ! -f "$data/train.pkl" ]; then
  reuse=()
  if [ -f datasets/synth-v1x/synth-v1x.json ]; then reuse=(--reuse datasets/synth-v1x)
  elif [ -f datasets/synth-v1w/synth-v1w.json ]; then reuse=(--reuse datasets/synth-v1w); fi
  m23d data synth-v1 datasets/synth-v1y --recipe synth-v1y "${reuse[@]}" --quiet
fi
start=(--resume "$run")
if [ ! -f "$run/last.pt" ]; then
  mkdir -p "$run"
  if [ -f "$carried" ]; then
    cp "$carried" "$run/last.pt"
    zcat "$records/train_log.jsonl.gz" > "$run/train_log.jsonl"
    cp "$records/val_log.jsonl" "$run/val_log.jsonl"
    echo "restored $run from $carried"
  else  # the first session of this run: a fresh optimiser and schedule at lr 3e-5, the rest as lite-m23d-x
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
