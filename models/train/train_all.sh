#!/usr/bin/env bash
# Regenerates every data set with the zfocus simulator and retrains every model in
# models/ from scratch, with fixed seeds. Run from the repository root:
#
#   python3 -m venv /work/venv-torch
#   /work/venv-torch/bin/pip install torch onnx onnxscript onnxruntime==1.31.1 numpy pillow
#   cargo build --release
#   bash models/train/train_all.sh            # DATA=/work/data-models PY=/work/venv-torch/bin/python
#
# Stages can be run alone: bash models/train/train_all.sh data|data-pipette|data-robot|pipette|robot-a-fast|robot-a|robot-b|golden|cards
# Data sets go to $DATA (outside the repository); nothing here is needed to build or
# test the Rust code. Heavy steps run under nice; torch uses at most 2 threads.
set -euo pipefail

ROOT=$(cd "$(dirname "$0")/../.." && pwd)
DATA=${DATA:-/work/data-models}
PY=${PY:-/work/venv-torch/bin/python}
ZFOCUS=${ZFOCUS:-$ROOT/target/release/zfocus}
TRAIN=$ROOT/models/train
OUT=$ROOT/models
STAGE=${1:-all}
mkdir -p "$DATA"

dataset() { # name, then sim dataset arguments; skipped when the folder is complete
  local name=$1; shift
  if [[ -f $DATA/$name/labels.csv ]]; then echo "data: $name exists"; return; fi
  echo "data: $name: zfocus sim dataset $*"
  nice -n 10 "$ZFOCUS" sim dataset "$@" --out "$DATA/$name"
}

PIPETTE="--scene pipette --from-um -120 --to-um 120 --spacing-um 30"
ROBOT="--from-um -5 --to-um 5 --spacing-um 1 --max-tilt-deg 20"
DB="--pose-step-deg 10 --depth-jitter-um 0.2"

data_pipette() {
  # Pipette (paper 2). Training and test seeds never overlap.
  dataset pipette-train    $PIPETTE --per-class 300 --seed 11
  # Paper 2's protocol (images at the class centres), with +-2 um of stage jitter.
  dataset pipette-train-c  $PIPETTE --per-class 100 --seed 12 --depth-jitter-um 4
  dataset pipette-test     $PIPETTE --per-class 80  --seed 911
  dataset pipette-test-c   $PIPETTE --per-class 30  --seed 912 --depth-jitter-um 0
}

data_robot() {
  # Robot A (paper 1): the yaw-0 pose database, pitch/roll on a 10-degree grid, depth
  # levels 1 um apart with +-0.1 um of stage jitter.
  dataset robot-a-train    --scene robot-a $ROBOT $DB --yaw-deg 0 --per-class 200 --seed 21
  dataset robot-a-test     --scene robot-a $ROBOT $DB --yaw-deg 0 --per-class 50  --seed 921
  dataset robot-a-test-u   --scene robot-a $ROBOT --pose-step-deg 10 --yaw-deg 0 --per-class 30 --seed 922
  dataset robot-a-test-yaw --scene robot-a $ROBOT $DB --per-class 8 --seed 923
  # Robot B: 20% of robot A's training set (440 of 2200 images), collected cell by cell
  # (--pose-cycle): every pitch-roll cell at every depth level, 15 of the 25 twice. With
  # poses drawn at random, 55 of the 275 cells had no image and every test error fell in one.
  dataset robot-b-train-cycle --scene robot-b $ROBOT $DB --pose-cycle --yaw-deg 0 --per-class 40 --seed 31
  dataset robot-b-test     --scene robot-b $ROBOT $DB --yaw-deg 0 --per-class 50  --seed 931
  dataset robot-b-test-u   --scene robot-b $ROBOT --pose-step-deg 10 --yaw-deg 0 --per-class 30 --seed 932
  dataset robot-b-test-yaw --scene robot-b $ROBOT $DB --per-class 8 --seed 933
}

pipette() {
  for loss in wloss ce; do
    name=pipette-depth; [[ $loss == ce ]] && name=pipette-depth-ce
    # --aux-reg 1.0: a training-only regression of the defocus beside the classes (pipette.py aux_loss);
    # --epochs 80: chosen on a validation split of pipette-train (pipette.py --val-frac 0.2).
    nice -n 10 "$PY" "$TRAIN/pipette.py" --loss $loss --name $name --out "$OUT" --seed 1 --aux-reg 1.0 --epochs 80 \
      --train "$DATA/pipette-train" "$DATA/pipette-train-c" --test "$DATA/pipette-test" --test-discrete "$DATA/pipette-test-c"
  done
}

robot_a_fast() {
  # The --arch fast robot A network: its convolutions and Hierarchy 1 are the shipped
  # robot A's (stage robot-a) and robot B's transfer base (stage robot-b); its own pooled
  # yaw head (rotation 98.55%) is not shipped. Written to $DATA/robot-a-fast, weights
  # $DATA/weights-fast.
  nice -n 10 "$PY" "$TRAIN/robot.py" a --arch fast --name robot-a --out "$DATA/robot-a-fast" \
    --weights-dir "$DATA/weights-fast" --zfocus "$ZFOCUS" --seed 1 --train "$DATA/robot-a-train" \
    --test "$DATA/robot-a-test" --test-uniform "$DATA/robot-a-test-u" --test-yaw "$DATA/robot-a-test-yaw"
  cp "$DATA/robot-a-fast/train-results/robot-a.json" "$OUT/train-results/robot-a-fast.json"
}

robot_a() {
  # The shipped robot A: the fast network's convolutions and Hierarchy 1 (needs stage
  # robot-a-fast), Hierarchy 2 anew on the unpooled stem map (rotation 99.82%).
  nice -n 10 "$PY" "$TRAIN/robot.py" a --arch fast-yaw25 --h2-from "$DATA/weights-fast/robot-a.pt" \
    --yaw-epochs 40 --yaw-copies 24 --name robot-a --out "$OUT" --weights-dir "$DATA/weights" \
    --zfocus "$ZFOCUS" --seed 1 --train "$DATA/robot-a-train" --test "$DATA/robot-a-test" \
    --test-uniform "$DATA/robot-a-test-u" --test-yaw "$DATA/robot-a-test-yaw"
}

robot_b() {
  # Transfer from the fast robot A (needs stage robot-a-fast) with every convolution
  # fine-tuned, 3 px shifts and +-15 degree rotations of the 440 training frames; the
  # yaw head on the unpooled stem map (fast-yaw25, as the shipped robot A).
  nice -n 10 "$PY" "$TRAIN/robot.py" b --arch fast-yaw25 --base "$DATA/weights-fast/robot-a.pt" --name robot-b --out "$OUT" \
    --weights-dir "$DATA/weights" --zfocus "$ZFOCUS" --seed 1 --epochs 400 --unfreeze 2 --unfreeze-stem \
    --conv-lr-scale 0.3 --augment-shift-px 3 --augment-rotate-deg 15 --yaw-epochs 40 --yaw-copies 24 \
    --train "$DATA/robot-b-train-cycle" \
    --test "$DATA/robot-b-test" --test-uniform "$DATA/robot-b-test-u" --test-yaw "$DATA/robot-b-test-yaw"
}

golden() { "$PY" "$TRAIN/export.py" golden --data "$DATA" --out "$OUT"; }
cards() { "$PY" "$TRAIN/export.py" cards --out "$OUT"; }

case $STAGE in
  data) data_pipette; data_robot ;;
  data-pipette) data_pipette ;;
  data-robot) data_robot ;;
  pipette) pipette ;;
  robot-a-fast) robot_a_fast ;;
  robot-a) robot_a ;;  # needs the robot-a-fast stage first
  robot-b) robot_b ;;  # needs the robot-a-fast stage first
  golden) golden ;;
  cards) cards ;;
  all) data_pipette; data_robot; pipette; robot_a_fast; robot_a; robot_b; golden; cards ;;
  *) echo "unknown stage $STAGE (data|pipette|robot-a-fast|robot-a|robot-b|golden|cards|all)" >&2; exit 2 ;;
esac
