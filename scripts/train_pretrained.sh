#!/usr/bin/env bash
# The pretrained-encoder model: build the data, compare the image encoders at equal steps, train the chosen one.
#   1. data: synth-v1w (120 training scenes, synth-v1's val/test), the real frames of ../shared/realdata
#      (RedKitchen = train, TUM fr1/rpy = the real val split), and their mix (real training pairs repeated)
#   2. the comparison (STAGE=compare): one run per encoder, CMP_STEPS steps each from the same start
#      (lite-m23d-720's weights: the from-scratch encoder keeps its own, the pretrained ones get theirs from
#      their wheels and a fresh decoder), then bench/compare_encoders.py on the same val pairs
#   3. the main run (STAGE=main): resume the chosen encoder's run for MINUTES of wall clock
#   4. the hybrid run (STAGE=hybrid): lite's own encoder plus the frozen XFeat descriptors on its coarse map
#      (preset lite-hybrid, starting exactly as lite-m23d-720), started or resumed for MINUTES
#   5. the stem run (STAGE=stem): lite-xfeat plus a trainable stem at 1/2 in its decoder (preset
#      lite-xfeat-stem), started from the XFeat comparison run (it starts identical to it) or resumed
#   6. the real-only fork (STAGE=hybrid-real): the hybrid's weights trained on RedKitchen alone, validated on
#      val_kitchen (how fast the training room's new views are learned)
#   7. the heading run (STAGE=heading): lite-m23d-720's weights on synth-v1w with every cloud turned by a random
#      heading (aug_yaw_rad = pi): can the matcher learn clouds of unknown heading, so the frame search needs
#      fewer guesses
#   8. the thick-cloud run (STAGE=thick): lite-m23d-720's weights on synth-v1w with Gaussian noise of up to 2 cm on
#      every training cloud (aug_thickness_m): real fused fragments are thicker than synthetic ones
#   9. the own-depth run (STAGE=own): lite-m23d-720's weights on synth-v1w + RedKitchen's fragments + RedKitchen's
#      images paired with their own depth frames (m23d data own-depth): real images against clouds that are
#      exactly their surface
#  10. the own-depth run with the image backbone frozen (STAGE=own-frozen; freeze_image_backbone): only the
#      geometry side and the matching layers adapt to the real frames
#  11. the TSDF-fragment run (STAGE=tsdf): the own-depth run's weights (runs/lite-own) on synth-v1w + RedKitchen's
#      fragments fused by TSDF (m23d data real --fusion tsdf: thinner, closer to the image's surface) + the
#      own-depth pairs: can the training room's fused fragments be learned once they are thin
# Usage: bash scripts/train_pretrained.sh compare|main|hybrid|stem|hybrid-real|heading|thick|own|own-frozen|tsdf [MINUTES]   (after scripts/setup.sh)
# Environment: CMP_STEPS (600), REAL_REPEAT (8), OWN_REPEAT (8; the own-depth run), ENCODER (xfeat; the main run's), MAIN_STEPS (80000)
set -euo pipefail
cd "$(dirname "$0")/.."
stage=${1:?usage: train_pretrained.sh compare|main|hybrid|stem|hybrid-real|heading|thick|own|own-frozen|tsdf [MINUTES]}
minutes=${2:-100}
cmp_steps=${CMP_STEPS:-600}
real_repeat=${REAL_REPEAT:-8}
init=checkpoints/lite-m23d-720-last.pt
mix=datasets/mix-v1w-real
source .venv/bin/activate

[ -f datasets/synth-v1w/synth-v1w.json ] || m23d data synth-v1 datasets/synth-v1w --recipe synth-v1w --quiet
[ -f datasets/real/metadata/train.pkl ] || m23d data real datasets/real
[ -f "$mix/metadata/train.pkl" ] || m23d data mix "$mix" --source synth=datasets/synth-v1w \
  --source "real=datasets/real:$real_repeat"

# the training settings every run shares (the start's schedule otherwise: srlm, both MAEs, lr decay 0.98/epoch)
common=(--data "$mix/metadata" --init-from "$init" --lr 1e-4 --epoch-pairs 300 --max-val-pairs 40
        --set photometric=true --threads 1 --workers 1 --no-progress)

# train_for CONFIG RUN DATA START...: train (started or resumed) for MINUTES of wall clock, appending to RUN.log
train_for() {
  local config=$1 run=$2 data=$3 status=0
  shift 3
  timeout -s INT -k 5m "${minutes}m" m23d train --config "$config" --data "$data" --out "$run" "$@" \
    --epoch-pairs 300 --max-val-pairs 40 --set photometric=true --threads 1 --workers 1 --no-progress \
    --max-steps "${MAIN_STEPS:-80000}" >> "$run.log" 2>&1 || status=$?
  [ "$status" = 0 ] || [ "$status" = 124 ] || { echo "error: training exited with $status" >&2; exit "$status"; }
}

# own_depth_pairs: RedKitchen's and TUM's frames paired with their own depth (m23d data own-depth) -> $own
own=datasets/real/metadata-own
own_depth_pairs() {
  [ -f "$own/train.pkl" ] || m23d data own-depth datasets/real --split train --split val_kitchen --split val
}

if [ "$stage" = compare ]; then
  for pair in lite:lite xfeat:lite-xfeat effnet:lite-effnet; do
    name=${pair%%:*} config=${pair#*:}
    run=runs/cmp-$name
    [ -f "$run/last.pt" ] && continue
    partial=(); [ "$config" = lite ] || partial=(--init-partial)
    m23d train --config "$config" --out "$run" "${common[@]}" "${partial[@]}" --max-steps "$cmp_steps" > "$run.log" 2>&1
  done
  python bench/compare_encoders.py runs/cmp-lite/last.pt runs/cmp-xfeat/last.pt runs/cmp-effnet/last.pt \
    --split "synth=datasets/synth-v1w/metadata/val.pkl" --split "real=datasets/real/metadata/val.pkl" \
    --max-pairs 60 --json docs/training/encoders-$cmp_steps.json | tee docs/training/encoders-$cmp_steps.md
elif [ "$stage" = main ]; then
  run=runs/cmp-${ENCODER:-xfeat}
  train_for "lite-${ENCODER:-xfeat}" "$run" "$mix/metadata" --resume "$run"
elif [ "$stage" = hybrid ]; then
  run=runs/lite-hybrid
  start=(--resume "$run")
  if [ ! -f "$run/last.pt" ]; then
    if [ -f checkpoints/lite-hybrid-last.pt ]; then  # the carried state (checkpoints/README.md)
      mkdir -p "$run" && cp checkpoints/lite-hybrid-last.pt "$run/last.pt"
    else
      start=(--init-from "$init" --init-partial --lr 5e-5)
    fi
  fi
  train_for lite-hybrid "$run" "$mix/metadata" "${start[@]}"
elif [ "$stage" = stem ]; then
  run=runs/lite-xfeat-stem
  start=(--resume "$run")
  [ -f "$run/last.pt" ] || start=(--init-from runs/cmp-xfeat/last.pt --init-partial --lr 1e-4)
  train_for lite-xfeat-stem "$run" "$mix/metadata" "${start[@]}"
elif [ "$stage" = hybrid-real ]; then
  # the hybrid's weights on real RedKitchen frames only, validated on val_kitchen (the training room, new views)
  run=runs/lite-hybrid-real kitchen=datasets/real/metadata-kitchen
  mkdir -p "$kitchen"
  ln -sf ../metadata/train.pkl "$kitchen/train.pkl" && ln -sf ../metadata/val_kitchen.pkl "$kitchen/val.pkl"
  start=(--resume "$run")
  [ -f "$run/last.pt" ] || start=(--init-from runs/lite-hybrid/last.pt --lr 5e-5)
  train_for lite-hybrid "$run" "$kitchen" "${start[@]}"
elif [ "$stage" = heading ]; then
  run=runs/lite-heading
  start=(--resume "$run")
  [ -f "$run/last.pt" ] || start=(--init-from "$init" --lr 5e-5 --set aug_yaw_rad=3.141592653589793)
  train_for lite "$run" datasets/synth-v1w/metadata "${start[@]}"
elif [ "$stage" = thick ]; then
  run=runs/lite-thick
  start=(--resume "$run")
  [ -f "$run/last.pt" ] || start=(--init-from "$init" --lr 5e-5 --set aug_thickness_m=0.02)
  train_for lite "$run" datasets/synth-v1w/metadata "${start[@]}"
elif [ "$stage" = own ] || [ "$stage" = own-frozen ]; then
  run=runs/lite-$stage ownmix=datasets/mix-v1w-real-own
  freeze=(); [ "$stage" = own ] || freeze=(--set freeze_image_backbone=true)
  own_depth_pairs
  [ -f "$ownmix/metadata/train.pkl" ] || m23d data mix "$ownmix" --source synth=datasets/synth-v1w \
    --source "real=datasets/real:$real_repeat" --source "own=$own:${OWN_REPEAT:-8}"
  start=(--resume "$run")
  [ -f "$run/last.pt" ] || start=(--init-from "$init" --lr 5e-5 "${freeze[@]}")
  train_for lite "$run" "$ownmix/metadata" "${start[@]}"
elif [ "$stage" = tsdf ]; then
  run=runs/lite-tsdf tsdf=datasets/real-tsdf tsdfmix=datasets/mix-v1w-tsdf-own
  [ -f "$tsdf/metadata/train.pkl" ] || m23d data real "$tsdf" --fusion tsdf
  own_depth_pairs
  [ -f "$tsdfmix/metadata/train.pkl" ] || m23d data mix "$tsdfmix" --source synth=datasets/synth-v1w \
    --source "real=$tsdf:$real_repeat" --source "own=$own:${OWN_REPEAT:-8}"
  start=(--resume "$run")
  if [ ! -f "$run/last.pt" ]; then
    [ -f runs/lite-own/last.pt ] || { echo "error: run the own stage first (runs/lite-own/last.pt)" >&2; exit 2; }
    start=(--init-from runs/lite-own/last.pt --lr 5e-5)
  fi
  train_for lite "$run" "$tsdfmix/metadata" "${start[@]}"
else
  echo "usage: train_pretrained.sh compare|main|hybrid|stem|hybrid-real|heading|thick|own|own-frozen|tsdf [MINUTES]" >&2; exit 2
fi
