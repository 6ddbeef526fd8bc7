#!/usr/bin/env bash
# Continue the default model's training run (lite, M23D) for MINUTES of wall clock, on a machine that
# may have nothing but this repository: rebuild synth-v1w if it is missing (~21 min on 2 cores), restore
# runs/lite-m23d from the carried state (checkpoints/README.md), train, then write the state and the
# records back into the repository (checkpoints/, docs/training/lite-m23d/) for the next session.
# Usage: bash scripts/continue_training.sh MINUTES   (after scripts/setup.sh)
set -euo pipefail
cd "$(dirname "$0")/.."
minutes=${1:?usage: continue_training.sh MINUTES}
run=runs/lite-m23d
records=docs/training/lite-m23d
carried=checkpoints/lite-m23d-last.pt
data=datasets/synth-v1w/metadata
source .venv/bin/activate

[ -f "$data/train.pkl" ] || m23d data synth-v1 datasets/synth-v1w --recipe synth-v1w --quiet
if [ ! -f "$run/last.pt" ]; then
  [ -f "$carried" ] || { echo "error: no $run/last.pt and no carried state $carried" >&2; exit 2; }
  mkdir -p "$run"
  cp "$carried" "$run/last.pt"
  zcat "$records/train_log.jsonl.gz" > "$run/train_log.jsonl"
  cp "$records/val_log.jsonl" "$run/val_log.jsonl"
  echo "restored $run from $carried"
fi
# SIGINT at the deadline: the trainer finishes its step and saves last.pt at that step
status=0
timeout -s INT -k 5m "${minutes}m" m23d train --config lite --data "$data" --out "$run" --resume "$run" \
  --max-steps 80000 --threads 1 --workers 1 --no-progress || status=$?
[ "$status" = 0 ] || [ "$status" = 124 ] || { echo "error: training exited with $status" >&2; exit "$status"; }
mkdir -p "$records"
gzip -c "$run/train_log.jsonl" > "$records/train_log.jsonl.gz"
cp "$run/val_log.jsonl" "$run/train_config.json" "$records/"
python -m m23d.train.carry "$run/last.pt" "$carried"   # without Adam's moments: ~23 MB instead of ~70
