#!/usr/bin/env bash
# Evaluate a training checkpoint the way docs/TRAINING.md ("Default model") reports it, writing every
# record the docs cite into RECORDS (named by the checkpoint's total steps S, read from its provenance):
#   1. export the checkpoint (the acceptance rule of its config)                  -> MODELS/m23d-S-exported.onnx
#   2. calibrate the acceptance rule on val, measure it on test (every CAL_EVERY-th pair) and write a copy of
#      the model that carries the chosen rule                                     -> RECORDS/calibrate_acceptance-S-everyK.txt,
#                                                                                    MODELS/m23d-S.onnx
#   3. m23d eval on test, refined and PnP-only (two processes, one thread each)   -> RECORDS/test-S-refine.json, test-S.json
#      and, with REAL_VAL (a real val split's .pkl), on it (every REAL_EVERY-th pair) -> RECORDS/realval-S-refine.json
#   4. the bundled sample (pose, inliers, success, RMSE, wall time) and overlay   -> RECORDS/sample-S.json, MODELS/overlay-S.png
#   5. the real TUM frame, 5 random rigid transforms (skipped without the frame) -> RECORDS/realdata_tum-S-refine.txt
#   6. the generalisation check on DATA and on each EXTRA_DATA                    -> RECORDS/generalisation-S[-NAME].{json,txt}
# Usage: bash scripts/evaluate_run.sh CHECKPOINT RECORDS DATA [EXTRA_DATA ...]   (DATA: a metadata folder)
# Environment: MODELS (default: eval-S beside the checkpoint), CAL_EVERY (3), EVAL_EVERY (1), GEN_PAIRS (60),
#   REAL_VAL (none), REAL_EVERY (3), EXPORT_SET (none: runtime matching settings for the export, e.g.
#   "refine_shrink=0.25", as `m23d export --set`). The calibrated rule is also stored in CHECKPOINT (--write-checkpoint), so a
#   later `m23d export CHECKPOINT` reproduces the calibrated model.
# About 15 min on the 2-core CPU for `lite` (2026-12-14: calibration ~7, the two evaluations ~6, the rest ~2).
set -euo pipefail
cd "$(dirname "$0")/.."
[ "$#" -ge 3 ] || { echo "usage: evaluate_run.sh CHECKPOINT RECORDS DATA [EXTRA_DATA ...]" >&2; exit 2; }
ckpt=$1 records=$2 data=$3
shift 3
for split in val test train; do
  [ -f "$data/$split.pkl" ] || { echo "error: $data/$split.pkl not found (DATA is a metadata folder)" >&2; exit 2; }
done
cal_every=${CAL_EVERY:-3}
eval_every=${EVAL_EVERY:-1}
gen_pairs=${GEN_PAIRS:-60}
sample=examples/synth-sample
[ -f .venv/bin/activate ] && source .venv/bin/activate

S=$(python -c "
import sys
from m23d.models import load_checkpoint
p = load_checkpoint(sys.argv[1]).provenance
print(p.get('total_steps', p.get('steps')))" "$ckpt")
models=${MODELS:-$(dirname "$ckpt")/eval-$S}
mkdir -p "$records" "$models"
echo "evaluating $ckpt at $S steps into $records (models in $models)"

export_set=()
for setting in ${EXPORT_SET:-}; do export_set+=(--set "$setting"); done
m23d export "$ckpt" -o "$models/m23d-$S-exported.onnx" "${export_set[@]}"
echo "calibrating the acceptance rule (every $cal_every pairs) ..."
calibration="$records/calibrate_acceptance-$S-every$cal_every.txt"
status=0
python bench/calibrate_acceptance.py --model "$models/m23d-$S-exported.onnx" --val "$data/val.pkl" --test "$data/test.pkl" \
  --every "$cal_every" --threads 2 --records "$models/calibration-records.json" --write-model "$models/m23d-$S.onnx" \
  --write-checkpoint "$ckpt" > "$calibration" 2>&1 || status=$?
# exit 1: no rule met both bounds (the chosen one is written all the same); anything else is an error
[ "$status" -le 1 ] || { cat "$calibration" >&2; exit "$status"; }
grep -A 1 "^chosen:" "$calibration"
m23d export "$models/m23d-$S.onnx" -o "$models/m23d-$S-pnponly.onnx" --set refine_radius_px=0

echo "evaluating on test (refined and PnP-only) ..."
m23d eval "$data/test.pkl" --model "$models/m23d-$S.onnx" --every "$eval_every" --threads 1 --quiet --summary-only \
  --out "$records/test-$S-refine.json" > "$models/eval-refine.txt" 2>&1 &
refined=$!
m23d eval "$data/test.pkl" --model "$models/m23d-$S-pnponly.onnx" --every "$eval_every" --threads 1 --quiet --summary-only \
  --out "$records/test-$S.json" > "$models/eval-pnponly.txt" 2>&1 &
pnponly=$!
wait "$refined" || { cat "$models/eval-refine.txt" >&2; exit 1; }
wait "$pnponly" || { cat "$models/eval-pnponly.txt" >&2; exit 1; }
if [ -n "${REAL_VAL:-}" ]; then
  echo "evaluating on the real val split $REAL_VAL (every ${REAL_EVERY:-3} pairs) ..."
  m23d eval "$REAL_VAL" --model "$models/m23d-$S.onnx" --every "${REAL_EVERY:-3}" --threads 2 --quiet --summary-only \
    --out "$records/realval-$S-refine.json" > "$models/eval-realval.txt" 2>&1 || { cat "$models/eval-realval.txt" >&2; exit 1; }
fi

echo "the bundled sample ..."
start=$(date +%s%N)
status=0
m23d register "$sample/image.png" "$sample/cloud.ply" --intrinsics "$sample/K.txt" --model "$models/m23d-$S.onnx" \
  --overlay "$models/overlay-$S.png" > "$models/sample-register.json" || status=$?
[ "$status" -le 1 ] || exit "$status"   # exit 1: no pose, or the pose was rejected
end=$(date +%s%N)
python - "$models/sample-register.json" "$sample" "$start" "$end" > "$records/sample-$S.json" <<'PY'
import json, sys
import numpy as np
from m23d_infer.io.readers import read_cloud, read_pose
from m23d_infer.metrics import rmse
result = json.load(open(sys.argv[1]))
folder = sys.argv[2]
error = None  # no pose found: its identity placeholder is no estimate
if result.get("pose_found"):
    error = rmse(read_cloud(f"{folder}/cloud.ply"), np.asarray(result["T_cam_from_cloud"]), read_pose(f"{folder}/gt_pose.txt"))
keep = ("success", "reason", "pose_found", "num_correspondences", "num_inliers", "inlier_coverage")
print(json.dumps({**{k: result.get(k) for k in keep}, "rmse_m": error, "wall_s": round((int(sys.argv[4]) - int(sys.argv[3])) / 1e9, 2),
                  "T_cam_from_cloud": result["T_cam_from_cloud"]}, indent=1))
PY
head -9 "$records/sample-$S.json"

echo "the real TUM frame ..."
status=0
python bench/eval_realdata.py --model "$models/m23d-$S.onnx" --transforms 5 > "$records/realdata_tum-$S-refine.txt" \
  2> "$models/realdata-stderr.txt" || status=$?
if [ "$status" = 3 ]; then  # bench/eval_realdata.py's FRAME_MISSING: no frame (e.g. without ../shared)
  rm "$records/realdata_tum-$S-refine.txt"
  echo "skipped the real TUM frame: $(cat "$models/realdata-stderr.txt")"
elif [ "$status" != 0 ]; then
  cat "$models/realdata-stderr.txt" >&2
  exit "$status"
fi

echo "generalisation ..."
python -m m23d.train.generalisation "$ckpt" --data "$data" --pairs "$gen_pairs" --threads 1 \
  --out "$records/generalisation-$S.json" > "$records/generalisation-$S.txt"
for extra in "$@"; do
  name=$(basename "$(dirname "$(realpath "$extra")")")   # datasets/synth-v1x/metadata -> synth-v1x
  python -m m23d.train.generalisation "$ckpt" --data "$extra" --pairs "$gen_pairs" --threads 1 \
    --out "$records/generalisation-$S-$name.json" > "$records/generalisation-$S-$name.txt"
done
echo "done: $records"
