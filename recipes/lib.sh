# shellcheck shell=bash
# The machinery the recipes share (recipes/<model>.sh): read by `source "$HERE/lib.sh"` after the
# script's settings, never run by itself. What the environment variables do is said at each script's top.
#
# The script sets, before sourcing:
#   REPO      the checkout (the default MPF6D is $REPO/.venv/bin/mpf6d when it is there)
#   RUN_DIR   where everything goes
#   STAGES    the stage names, in order; stage NAME runs the script's function do_NAME
# and, for the functions that read them:
#   SYNTH_ARGS  mpf6d synth arguments of every data set (synth_set)
#   EVAL_ARGS   mpf6d eval arguments (eval_set)
#   EXPECTED    the card's figures, printed after the evaluation (summary)
#   MPF6D       optional: the mpf6d command
#
# Sourcing it reads the environment (RECIPE_STAGES, RECIPE_TOY, RECIPE_FRAMES, RECIPE_STEPS,
# RECIPE_DRY_RUN, MPF6D), refuses an unknown stage (exit 2), exports EGL_PLATFORM and OMP_WAIT_POLICY
# unless set, and sets:
#   MPF6D     the mpf6d command     DRY       1 on a dry run (print every command, run and write nothing)
#   FRAMES    RECIPE_FRAMES or ""   STEPS     RECIPE_STEPS or ""      (RECIPE_TOY=1: 2 and 2 unless given)
#   SELECTED  the stages to run     DATA, TRAIN, DONE   RUN_DIR/data, RUN_DIR/train, RUN_DIR/.done
# It defines:
#   run CMD...                 run a command, or print it ("+ CMD...") on a dry run
#   size_check                 a RUN_DIR keeps the sizes it was made with (RUN_DIR/.done/size)
#   stage NAME FUNCTION        run FUNCTION unless NAME is not selected or done; then RUN_DIR/.done/NAME
#   frames N                   N, or RECIPE_FRAMES for a split that renders any
#   synth_set "NAME SEED TRAIN TEST [mpf6d synth arguments...]"   render one data set into DATA/NAME
#   join_sets UNION SET...     DATA/UNION: the train scene folders of each SET, linked in order
#   train_sets STEPS_BEFORE [KEY=VALUE...]   the --set arguments of mpf6d train, one a line
#   train_stage DIR CONFIG "KEY=VALUE..." [mpf6d train arguments...]   a new training run, or the
#                              interrupted one in DIR resumed
#   eval_set NAME SET CHECKPOINT   mpf6d eval of CHECKPOINT on DATA/SET, its table in RUN_DIR/eval/NAME
#   summary                    every RUN_DIR/eval/*/table.txt, then EXPECTED
#   run_recipe MODEL           the recipe: its first line, size_check, every stage in order, the summary
#                              when eval is selected

if [[ ${BASH_SOURCE[0]} == "$0" ]]; then
  echo "recipes/lib.sh: the recipes' machinery; run recipes/<model>.sh instead" >&2
  exit 2
fi
declare -p STAGES &> /dev/null || { echo "recipes/lib.sh: the recipe sets no STAGES" >&2; exit 2; }

# ---- the environment ------------------------------------------------------------------------------
if [[ -z ${MPF6D:-} ]]; then
  if [[ -x $REPO/.venv/bin/mpf6d ]]; then MPF6D=$REPO/.venv/bin/mpf6d; else MPF6D=mpf6d; fi
fi
DRY=${RECIPE_DRY_RUN:-0}
if [[ ${RECIPE_TOY:-0} == 1 ]]; then
  RECIPE_FRAMES=${RECIPE_FRAMES:-2}
  RECIPE_STEPS=${RECIPE_STEPS:-2}
fi
FRAMES=${RECIPE_FRAMES:-}
STEPS=${RECIPE_STEPS:-}
SELECTED=${RECIPE_STAGES:-${STAGES[*]}}
for s in $SELECTED; do
  [[ " ${STAGES[*]} " == *" $s "* ]] || { echo "recipe: unknown stage '$s' (stages: ${STAGES[*]})" >&2; exit 2; }
done
export EGL_PLATFORM=${EGL_PLATFORM:-surfaceless}   # headless rendering (docs/synthetic_data.md)
export OMP_WAIT_POLICY=${OMP_WAIT_POLICY:-PASSIVE}  # as the Makefile: spinning threads slow the workers

DATA=$RUN_DIR/data
# shellcheck disable=SC2034  # TRAIN: the run folders of the scripts' stages
TRAIN=$RUN_DIR/train
DONE=$RUN_DIR/.done

# ---- stages and their markers ---------------------------------------------------------------------
run() {  # run a command, or print it (RECIPE_DRY_RUN=1)
  if [[ $DRY == 1 ]]; then printf '+'; printf ' %q' "$@"; printf '\n'; else "$@"; fi
}

size_check() {  # a RUN_DIR keeps the sizes it was made with
  local size="frames=${FRAMES:-full} steps=${STEPS:-full}"
  [[ $DRY == 1 ]] && return 0
  mkdir -p "$DONE"
  if [[ -f $DONE/size ]]; then
    local had; had=$(cat "$DONE/size")
    [[ $had == "$size" ]] || { echo "recipe: $RUN_DIR was made with $had, not $size: choose another RUN_DIR" >&2; exit 2; }
  else
    echo "$size" > "$DONE/size"
  fi
}

stage() {  # stage NAME FUNCTION: run it unless it is not selected or already done
  local name=$1 fn=$2
  if [[ " $SELECTED " != *" $name "* ]]; then return 0; fi
  if [[ -f $DONE/$name ]]; then
    echo "== stage $name: skip (done $(cat "$DONE/$name"); remove $DONE/$name to run it again)"
    return 0
  fi
  echo "== stage $name: start ($(date -u '+%Y-%m-%d %H:%M:%S UTC'))"
  "$fn"
  [[ $DRY == 1 ]] && return 0
  date -u '+%Y-%m-%d %H:%M:%S UTC' > "$DONE/$name"
  echo "== stage $name: done"
}

# ---- data -----------------------------------------------------------------------------------------
frames() {  # frames N: N, or RECIPE_FRAMES for a split that renders any
  if [[ -n $FRAMES && $1 != 0 ]]; then echo "$FRAMES"; else echo "$1"; fi
}

synth_set() {  # synth_set "NAME SEED TRAIN TEST [mpf6d synth arguments...]"
  local name seed train test
  local -a extra
  read -r name seed train test _ <<< "$1"
  read -r -a extra <<< "$1"
  extra=("${extra[@]:4}")
  run "$MPF6D" synth "${SYNTH_ARGS[@]}" ${extra[@]+"${extra[@]}"} --out "$DATA/$name" --seed "$seed" \
    --train-frames "$(frames "$train")" --test-frames "$(frames "$test")" --no-progress
}

join_sets() {  # join_sets UNION SET...: the train scene folders of each SET, linked in order
  local union=$1 first=$2 i=0 set scene
  shift
  run mkdir -p "$DATA/$union/train"
  for f in models camera.json mpf6d_synth.json; do run ln -sfn "../$first/$f" "$DATA/$union/$f"; done
  for set in "$@"; do
    if [[ $DRY == 1 ]]; then echo "+ # link $DATA/$set/train/* as $DATA/$union/train/NNNNNN, numbered on"; continue; fi
    for scene in "$DATA/$set/train"/*/; do
      scene=$(basename "$scene")
      ln -sfn "../../$set/train/$scene" "$DATA/$union/train/$(printf %06d "$i")"
      i=$((i + 1))
    done
  done
}

# ---- training -------------------------------------------------------------------------------------
train_sets() {  # train_sets [STEPS_BEFORE] [KEY=VALUE...]: one --set for mpf6d train (a second would replace
  # the first): the stage's own values, and at toy size train.max_steps (STEPS more than the run has)
  local before=$1
  shift
  local -a sets=("$@")
  if [[ -n $STEPS ]]; then sets+=("train.max_steps=$((before + STEPS))" train.val_max_frames=2); fi
  if [[ ${#sets[@]} -gt 0 ]]; then printf '%s\n' --set "${sets[@]}"; fi
}

train_stage() {  # train_stage DIR CONFIG "KEY=VALUE..." [mpf6d train arguments...]: a new run from CONFIG
  # (the stage's run-length values given as the third argument), or the interrupted one resumed
  local dir=$1 config=$2 stage_sets=$3
  shift 3
  local -a sets
  # shellcheck disable=SC2086  # stage_sets: words without spaces
  mapfile -t sets < <(train_sets 0 $stage_sets)
  if [[ -f $dir/last.pt ]]; then
    echo "   $dir holds an interrupted run: resuming it from its last.pt"
    run "$MPF6D" train --out "$dir" --resume ${sets[@]+"${sets[@]}"}
    return
  fi
  if [[ -d $dir ]] && ! compgen -G "$dir/*.pt" > /dev/null; then
    echo "   $dir stopped before its first checkpoint: starting it again"
    run rm -rf -- "$dir"
  fi
  run "$MPF6D" train --config "$config" --out "$dir" "$@" ${sets[@]+"${sets[@]}"}
}

# ---- evaluation -----------------------------------------------------------------------------------
eval_set() {  # eval_set NAME SET CHECKPOINT: mpf6d eval on DATA/SET, its table in RUN_DIR/eval/NAME/table.txt
  local name=$1 set=$2 checkpoint=$3
  run mkdir -p "$RUN_DIR/eval/$name"
  if [[ $DRY == 1 ]]; then
    run "$MPF6D" eval --checkpoint "$checkpoint" --data "$DATA/$set" "${EVAL_ARGS[@]}" --out "$RUN_DIR/eval/$name"
  else
    "$MPF6D" eval --checkpoint "$checkpoint" --data "$DATA/$set" "${EVAL_ARGS[@]}" --out "$RUN_DIR/eval/$name" \
      | tee "$RUN_DIR/eval/$name/table.txt"
  fi
}

summary() {
  echo
  echo "== evaluation (RUN_DIR/eval/*/table.txt)"
  local t found=0
  for t in "$RUN_DIR"/eval/*/table.txt; do
    [[ -f $t ]] || continue
    found=1
    echo "-- $(basename "$(dirname "$t")"): $(dirname "$t")"
    cat "$t"
  done
  [[ $found == 1 ]] || echo "(no evaluation yet: stage eval has not run)"
  echo
  echo "$EXPECTED"
}

# ---- the whole recipe -----------------------------------------------------------------------------
run_recipe() {  # run_recipe MODEL: every selected stage in STAGES' order (stage NAME: do_NAME), then the summary
  local name
  echo "recipe $1: RUN_DIR $RUN_DIR, stages: $SELECTED${FRAMES:+, $FRAMES frames a split}${STEPS:+, $STEPS steps a training stage}"
  size_check
  for name in "${STAGES[@]}"; do stage "$name" "do_$name"; done
  if [[ " $SELECTED " == *" eval "* ]]; then summary; fi
}
