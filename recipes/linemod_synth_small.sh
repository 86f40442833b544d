#!/usr/bin/env bash
# Rebuilds checkpoints/linemod_synth_small.pt from nothing: data, every training stage, export, evaluation
# (docs/models.md, "linemod_synth_small"). On 2 CPU cores about six and a half hours of training, with demo_small's
# first 20 epochs (its warm start) about eight and a half.
#
#   bash recipes/linemod_synth_small.sh [RUN_DIR]    # default RUN_DIR: runs/recipe_linemod_synth_small
#
# Stages, in order (each prints "== stage NAME" as it starts):
#   data          render the training, test and harder test sets of the six LineMOD meshes (mpf6d synth)
#   warm_start    demo_small's stages data and joint_gt (recipes/demo_small.sh in DEMO_RUN_DIR): the
#                 weights of its epoch 20 (best.pt); --init loads every tensor, the class rows of the
#                 obj_ids both know (1 and 5) included
#   joint         stage 1: joint training from the warm start, 16 epochs (the lr decay and the switch to
#                 predicted masks when the margins say so: after epoch 8 when it was first trained)
#   anneal        stage 2: 2 epochs from epoch 16, lr 3e-4 -> 0 by a cosine
#   anneal2       stage 3: the same again for 3 epochs, validated with ICP; its best.pt goes on
#   seg_stride4   stage 4: the segmentation alone at output stride 4, 3 epochs
#   seg_instance  stage 5: the segmentation alone with instance-size weights, 2 epochs
#   seg_fullres   stage 6: the segmentation alone on the full-resolution frame, one epoch (seed 1)
#   seg_fullres2  stage 6, second epoch: a new cosine from its end (seed 2, mask dilation 5)
#   seg_fullres3  stage 6, third epoch: a new cosine from its end (seed 3)
#   seg_transfer  stage 7: the segmentation alone with the strong photometric augmentation and photographs
#                 behind the objects, 2 epochs (for frames of another renderer, issue #49)
#   export        the weights-only copy with the inference settings chosen on validation
#   eval          mpf6d eval on the 500 test frames (seed 301) and the 200 harder ones (seed 302), then
#                 the card's figures beside them
#
# The settings: the training configs are recipes/linemod_synth_small/<stage>.yaml (each the previous
# stage's `base:` plus what changed); data, export and the expected figures are the variables below.
# Nothing else is passed to mpf6d.
# The machinery (stages, their .done markers, resumed runs, the environment below) is recipes/lib.sh.
#
# Resumable: a stage that succeeded writes RUN_DIR/.done/<stage> and is skipped on a rerun ("skip");
# remove that file to run it again. An interrupted training stage continues from its run folder's
# last.pt (mpf6d train --resume: the same run, exactly); one stopped before its first checkpoint starts
# again. mpf6d synth completes an interrupted data set by itself.
#
# Environment:
#   RECIPE_STAGES="data joint"  run only these stages (names above; default: all)
#   RECIPE_TOY=1      toy size (tests): RECIPE_FRAMES=2 and RECIPE_STEPS=2 unless these are given
#   RECIPE_FRAMES=N   every split that renders frames renders N instead (0 stays 0); a toy run of the
#                     training stages wants more (e.g. 24: batches of 16 frames after the hold-out)
#   RECIPE_STEPS=N    every training stage stops after N more steps (train.max_steps)
#   RECIPE_DRY_RUN=1  print the commands (one per line, after "+ "), run and write nothing
#   MPF6D             the mpf6d command (default: this checkout's .venv/bin/mpf6d, else mpf6d on PATH)
#   LINEMOD_MODELS    the six LineMOD meshes (default: ../shared/data/linemod_models beside this checkout)
#   DEMO_RUN_DIR      where the warm start's demo_small stages run (default: RUN_DIR/demo_small; a
#                     RUN_DIR of recipes/demo_small.sh made at the same size serves, its done stages skipped)
# A RUN_DIR keeps the sizes it was made with (RUN_DIR/.done/size): another size there is refused.
set -euo pipefail

HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
REPO=$(dirname "$HERE")
RUN_DIR=${1:-runs/recipe_linemod_synth_small}
CONFIGS=$HERE/linemod_synth_small
LINEMOD_MODELS=${LINEMOD_MODELS:-$REPO/../shared/data/linemod_models}
DEMO_RUN_DIR=${DEMO_RUN_DIR:-$RUN_DIR/demo_small}

# ---- settings -------------------------------------------------------------------------------------
# data (docs/models.md, "linemod_synth_small"): the six meshes read in place, LineMOD camera and
# distances, 3-6 objects a frame on a table with 2-5 clutter shapes, a floating occluder in 30 % of them
SYNTH_ARGS=(--models "$LINEMOD_MODELS" --camera linemod --layout table --objects-per-frame 3-6
            --distractors 2-5 --occluders 0.3)
#           name               seed  train  test  backgrounds and depth       what for
DATA_SETS=("lm_ship_data       300   4800   0     --depth-noise kinect --backgrounds skimage --photo-share 0.5"
           # ^ stages 1-6: 4,560 frames train, 240 held out (val-split heldout)
           "lm_ship_test       301   0      500   --depth-noise kinect"
           # ^ the figures: procedural backgrounds
           "lm_ship_test_hard  302   0      200   --depth-noise 0.004 --dark-dropout 0.3 --specular-dropout 0.5 --backgrounds skimage --photo-share 1")
           # ^ the figures on harder frames: photographs only, 2.7x Kinect's depth noise, dropout

# the warm start: recipes/demo_small.sh's copy of its stage 1 after epoch 20 (the card's runs/demo_best_ws.pt)
WARM_START=$DEMO_RUN_DIR/ckpt/joint_gt_best.pt
# export (mpf6d export --weights-only): inference settings set after stage 6 on validation; the others
# (median vote, dilation 5, 40 ICP iterations from 512 points) are stage 6's config
EXPORT_SET=(model.mask_components=3 model.icp_starts=turns_flips model.icp_start_margin=0.02 model.icp_metric=plane)
EXPORT_OBJECTS_FROM=lm_ship_data  # --objects-from: 2,000 points spread over each mesh's surface
EVAL_ARGS=(--split test --protocol linemod --overlays 0)
EVAL_SETS=(test:lm_ship_test harder:lm_ship_test_hard)   # RUN_DIR/eval/NAME: data set

EXPECTED=$(cat <<'EOF'
The card's figures (docs/models.md, linemod_synth_small; 2026-12-25):
  test, 500 frames of seed 301: ADD(-S) < 0.1 d 91.5 % class mean, 91.4 % pooled; ape 89.9, can 92.4,
  driller 94.2, eggbox 92.2, glue 91.6, holepuncher 88.6 %; not found 28 of 2,228; mean ADD(-S) 17.5 mm.
  harder, 200 frames of seed 302: 87.7 % class mean, 87.6 % pooled; ape 75.3, can 95.9, driller 87.7,
  eggbox 93.0, glue 86.9, holepuncher 87.2 %; not found 9 of 878; mean ADD(-S) 28.2 mm.
A rerun trains on today's code, fixed since in ways that change the bits (stage 1's epochs 9-14 ran the
frame segmentation in train mode; until 52846cd the data workers repeated the augmentation of
the first epoch of each part of a run), so expect figures near these, not the same ones.
EOF
)

# ---- machinery: recipes/lib.sh --------------------------------------------------------------------
# the stages in order (stage NAME runs do_NAME below); lib.sh reads the environment, then defines
# run, stage (the .done markers), synth_set, train_stage (a resumed run) and the rest
STAGES=(data warm_start joint anneal anneal2 seg_stride4 seg_instance seg_fullres seg_fullres2 seg_fullres3 seg_transfer
        export eval)
# shellcheck source=SCRIPTDIR/lib.sh
source "$HERE/lib.sh"

# ---- stages ---------------------------------------------------------------------------------------
do_data() {
  if [[ $DRY != 1 && ! -d $LINEMOD_MODELS ]]; then
    echo "recipe: no LineMOD meshes in $LINEMOD_MODELS (set LINEMOD_MODELS)" >&2
    exit 2
  fi
  local set
  for set in "${DATA_SETS[@]}"; do synth_set "$set"; done
}

do_warm_start() {  # demo_small's stage 1 to epoch 20, by its own recipe (at the same sizes; a dry run too)
  echo "   recipes/demo_small.sh, stages data and joint_gt, in $DEMO_RUN_DIR"
  RECIPE_STAGES="data joint_gt" bash "$HERE/demo_small.sh" "$DEMO_RUN_DIR"
  if [[ $DRY != 1 && ! -f $WARM_START ]]; then
    echo "recipe: recipes/demo_small.sh left no $WARM_START" >&2
    exit 1
  fi
}

do_joint() {  # stage 1
  train_stage "$TRAIN/joint" "$CONFIGS/joint.yaml" "" --data "$DATA/lm_ship_data" --val-split heldout \
    --init "$WARM_START"
}

do_anneal() {  # stage 2
  train_stage "$TRAIN/anneal" "$CONFIGS/anneal.yaml" "" --data "$DATA/lm_ship_data" --val-split heldout \
    --init "$TRAIN/joint/last.pt"
}

do_anneal2() {  # stage 3 (its best.pt goes on)
  train_stage "$TRAIN/anneal2" "$CONFIGS/anneal2.yaml" "" --data "$DATA/lm_ship_data" --val-split heldout \
    --init "$TRAIN/anneal/last.pt"
}

do_seg_stride4() {  # stage 4
  train_stage "$TRAIN/seg_stride4" "$CONFIGS/seg_stride4.yaml" "" --data "$DATA/lm_ship_data" \
    --val-split heldout --init "$TRAIN/anneal2/best.pt"
}

do_seg_instance() {  # stage 5
  train_stage "$TRAIN/seg_instance" "$CONFIGS/seg_instance.yaml" "" --data "$DATA/lm_ship_data" \
    --val-split heldout --init "$TRAIN/seg_stride4/last.pt"
}

do_seg_fullres() {  # stage 6, epoch 1
  train_stage "$TRAIN/seg_fullres" "$CONFIGS/seg_fullres.yaml" "" --data "$DATA/lm_ship_data" \
    --val-split heldout --init "$TRAIN/seg_instance/last.pt"
}

do_seg_fullres2() {  # stage 6, epoch 2
  train_stage "$TRAIN/seg_fullres2" "$CONFIGS/seg_fullres2.yaml" "" --data "$DATA/lm_ship_data" \
    --val-split heldout --init "$TRAIN/seg_fullres/last.pt"
}

do_seg_fullres3() {  # stage 6, epoch 3
  train_stage "$TRAIN/seg_fullres3" "$CONFIGS/seg_fullres3.yaml" "" --data "$DATA/lm_ship_data" \
    --val-split heldout --init "$TRAIN/seg_fullres2/last.pt"
}

do_seg_transfer() {  # stage 7
  train_stage "$TRAIN/seg_transfer" "$CONFIGS/seg_transfer.yaml" "" --data "$DATA/lm_ship_data" \
    --val-split heldout --init "$TRAIN/seg_fullres3/last.pt"
}

do_export() {
  run "$MPF6D" export --checkpoint "$TRAIN/seg_transfer/last.pt" --out "$RUN_DIR/linemod_synth_small.pt" \
    --weights-only --set "${EXPORT_SET[@]}" --objects-from "$DATA/$EXPORT_OBJECTS_FROM"
}

do_eval() {
  local pair
  for pair in "${EVAL_SETS[@]}"; do eval_set "${pair%%:*}" "${pair#*:}" "$RUN_DIR/linemod_synth_small.pt"; done
}

run_recipe linemod_synth_small
