#!/usr/bin/env bash
# Rebuilds checkpoints/demo_small.pt from nothing: data, every training stage, export, evaluation
# (docs/models.md, "demo_small"). On 2 CPU cores about five hours of training.
#
#   bash recipes/demo_small.sh [RUN_DIR]          # default RUN_DIR: runs/recipe_demo_small
#
# Stages, in order (each prints "== stage NAME" as it starts):
#   data          render the four data sets (mpf6d synth) and join seeds 100 and 101 as data/ship_union
#   joint_gt      stage 1, epochs 1-20: joint training from random weights (GT masks until the warm-up
#                 switch); its best.pt, exported, is the warm start of recipes/linemod_synth_small.sh
#   joint_pred    stage 1, epochs 21-25: the same run resumed (predicted masks)
#   anneal        stage 2: 4 epochs from epoch 25, lr 3e-4 -> 0 by a cosine
#   seg_stride4   stage 3: the segmentation alone at output stride 4, one epoch of 14,400 frames
#   seg_instance  stage 4: the segmentation alone with instance-size weights, one epoch
#   export        the weights-only copy with the inference settings chosen on validation
#   eval          mpf6d eval on the demo's 40 test frames (seed 1), then the card's figures beside it
#
# The settings: the training configs are recipes/demo_small/<stage>.yaml (each the previous stage's
# `base:` plus what changed); data, run lengths of the parts, export and the expected figures are the
# variables below. Nothing else is passed to mpf6d.
# The machinery (stages, their .done markers, resumed runs, the environment below) is recipes/lib.sh.
#
# Resumable: a stage that succeeded writes RUN_DIR/.done/<stage> and is skipped on a rerun ("skip");
# remove that file to run it again. An interrupted training stage continues from its run folder's
# last.pt (mpf6d train --resume: the same run, exactly); one stopped before its first checkpoint starts
# again. mpf6d synth completes an interrupted data set by itself.
#
# Environment:
#   RECIPE_STAGES="data joint_gt"  run only these stages (names above; default: all)
#   RECIPE_TOY=1      toy size (tests): RECIPE_FRAMES=2 and RECIPE_STEPS=2 unless these are given
#   RECIPE_FRAMES=N   every split that renders frames renders N instead (0 stays 0); a toy run of the
#                     training stages wants more (e.g. 24: batches of 16 frames after the hold-out)
#   RECIPE_STEPS=N    every training stage stops after N more steps (train.max_steps)
#   RECIPE_DRY_RUN=1  print the commands (one per line, after "+ "), run and write nothing
#   MPF6D             the mpf6d command (default: this checkout's .venv/bin/mpf6d, else mpf6d on PATH)
# A RUN_DIR keeps the sizes it was made with (RUN_DIR/.done/size): another size there is refused.
set -euo pipefail

HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
REPO=$(dirname "$HERE")
RUN_DIR=${1:-runs/recipe_demo_small}
CONFIGS=$HERE/demo_small

# ---- settings -------------------------------------------------------------------------------------
# data (docs/models.md, "demo_small"): mpf6d synth --models default, 2-4 objects a frame, the other
# generator settings at their defaults (LineMOD camera, table layout, Kinect-like depth noise)
SYNTH_ARGS=(--models default --objects-per-frame 2-4)
#           name        seed  train  test   what for
DATA_SETS=("ship_data   100   4800   10"   # stages 1-2: 4,560 train, 240 held out (val-split heldout)
           "ship_data2  101   9600   0"    # stages 3-4, joined with ship_data
           "ship_val    102   0      240"  # stages 3-4: validation
           "demo_test   1     0      40")  # the figures: make demo's 40 test frames (its seed 1)
UNION=ship_union                # stages 3-4: the scene folders of these, linked in this order
UNION_OF=(ship_data ship_data2)

JOINT_GT_EPOCHS=20              # stage 1's first part: epochs 1-20 (its best.pt: the linemod warm start)
# stage 1 to its end (25): joint.yaml's train.epochs, read from it (the only `epochs:` of the file)
JOINT_EPOCHS=$(sed -n 's/^  epochs: *\([0-9][0-9]*\) *$/\1/p' "$CONFIGS/joint.yaml")
# export (mpf6d export --weights-only): inference settings set after stage 4 on validation; the others
# (median vote, dilation 3, 40 ICP iterations from 512 points, 13 starts) are stage 4's config
EXPORT_SET=(model.mask_components=3 model.icp_metric=plane)
EXPORT_OBJECTS_FROM=ship_val    # --objects-from: 2,000 points spread over each mesh's surface
EVAL_ARGS=(--split test --protocol linemod)

EXPECTED=$(cat <<'EOF'
The card's figures (docs/models.md, demo_small; 2026-12-21, e300744), the demo's 40 test frames:
  ADD(-S) < 0.1 d: 91.6 % class mean and pooled (109 of 119); drill 100.0, bracket 84.6, mug 89.5,
  duck 90.9, stairs 100.0, can 84.6 %; not found 2 of 119 (1.7 %); mean ADD(-S) 7.2 mm (class mean).
A rerun trains on today's code, fixed since in ways that change the bits (stage 1's epochs 21-24 ran the
frame segmentation in train mode; until 52846cd the data workers repeated the augmentation of
the first epoch of each part of a run), so expect figures near these, not the same ones.
EOF
)

[[ $JOINT_EPOCHS =~ ^[0-9]+$ ]] || { echo "recipe: no train.epochs in $CONFIGS/joint.yaml" >&2; exit 2; }

# ---- machinery: recipes/lib.sh --------------------------------------------------------------------
# the stages in order (stage NAME runs do_NAME below); lib.sh reads the environment, then defines
# run, stage (the .done markers), synth_set, train_stage (a resumed run) and the rest
STAGES=(data joint_gt joint_pred anneal seg_stride4 seg_instance export eval)
# shellcheck source=SCRIPTDIR/lib.sh
source "$HERE/lib.sh"

# ---- stages ---------------------------------------------------------------------------------------
do_data() {
  local set
  for set in "${DATA_SETS[@]}"; do synth_set "$set"; done
  join_sets "$UNION" "${UNION_OF[@]}"
}

do_joint_gt() {  # stage 1, epochs 1-20 (the card: its first two parts)
  train_stage "$TRAIN/joint" "$CONFIGS/joint.yaml" "train.epochs=$JOINT_GT_EPOCHS" \
    --data "$DATA/ship_data" --val-split heldout
  run mkdir -p "$RUN_DIR/ckpt"
  # the weights recipes/linemod_synth_small.sh starts from (its card: runs/demo_best_ws.pt)
  run "$MPF6D" export --checkpoint "$TRAIN/joint/best.pt" --out "$RUN_DIR/ckpt/joint_gt_best.pt" \
    --weights-only --set model.translation_vote=median
}

do_joint_pred() {  # stage 1, epochs 21-25: the same run resumed
  local -a sets
  mapfile -t sets < <(train_sets "${STEPS:-0}" "train.epochs=$JOINT_EPOCHS")
  run "$MPF6D" train --out "$TRAIN/joint" --resume "${sets[@]}"
}

do_anneal() {  # stage 2
  train_stage "$TRAIN/anneal" "$CONFIGS/anneal.yaml" "" --data "$DATA/ship_data" --val-split heldout \
    --init "$TRAIN/joint/last.pt"
}

do_seg_stride4() {  # stage 3
  train_stage "$TRAIN/seg_stride4" "$CONFIGS/seg_stride4.yaml" "" --data "$DATA/$UNION" \
    --val-data "$DATA/ship_val" --val-split test --init "$TRAIN/anneal/last.pt"
}

do_seg_instance() {  # stage 4
  train_stage "$TRAIN/seg_instance" "$CONFIGS/seg_instance.yaml" "" --data "$DATA/$UNION" \
    --val-data "$DATA/ship_val" --val-split test --init "$TRAIN/seg_stride4/last.pt"
}

do_export() {
  run "$MPF6D" export --checkpoint "$TRAIN/seg_instance/last.pt" --out "$RUN_DIR/demo_small.pt" --weights-only \
    --set "${EXPORT_SET[@]}" --objects-from "$DATA/$EXPORT_OBJECTS_FROM"
}

do_eval() {
  eval_set test demo_test "$RUN_DIR/demo_small.pt"
}

run_recipe demo_small
