#!/usr/bin/env bash
# The loop's latency budget (issue 23): `zfocus track --sim --latency` over 10 000 frames
# of each path, the GPR one at 256 x 256 (platform-a, platform-b), the CNN and the hybrid
# on robot-a, each `RUNS` times; prints each run's per-stage medians and its
# frame -> ack and frame -> piezo applied figures (median, p99, max; us).
#
#   scripts/bench-latency.sh [ZFOCUS] [RUNS]
#
# ZFOCUS defaults to target/release/zfocus (build it with `cargo build --release`; a
# debug build measures the debug build). RUNS defaults to 3. Each run's JSON is kept in
# ${OUT:-target/bench-latency}/ (made if missing); a run whose file is there already is
# refused before anything runs (remove the folder, or set OUT to another).
# BUSY_POLL_US (default 0) is passed to `track --busy-poll-us`: the host and the simulated
# controller read the pty without sleeping for up to that long while they wait.
set -euo pipefail
cd "$(dirname "$0")/.."
ZFOCUS=${1:-target/release/zfocus}
RUNS=${2:-3}
OUT=${OUT:-target/bench-latency}
BUSY_POLL_US=${BUSY_POLL_US:-0}
if [[ ! -x "$ZFOCUS" ]]; then
  echo "no zfocus at $ZFOCUS: cargo build --release (or pass the binary)" >&2
  exit 2
fi
if ! [[ "$BUSY_POLL_US" =~ ^[0-9]+$ ]]; then
  echo "BUSY_POLL_US must be a whole number of microseconds, not '$BUSY_POLL_US'" >&2
  exit 2
fi
if ! [[ "$RUNS" =~ ^[1-9][0-9]*$ ]]; then
  echo "RUNS must be a positive whole number, not '$RUNS'" >&2
  exit 2
fi
mkdir -p "$OUT"
for run in $(seq 1 "$RUNS"); do
  for name in platform-a-gpr platform-b-gpr robot-a-cnn robot-a-hybrid; do
    if [[ -e "$OUT/run${run}-${name}.json" ]]; then
      echo "$OUT/run${run}-${name}.json exists: remove $OUT or set OUT to another folder" >&2
      exit 2
    fi
  done
done
for run in $(seq 1 "$RUNS"); do
  for cfg in "platform-a gpr 1" "platform-b gpr 2" "robot-a cnn 1" "robot-a hybrid 1"; do
    read -r scene estimator seed <<<"$cfg"
    file="$OUT/run${run}-${scene}-${estimator}.json"
    "$ZFOCUS" track --sim --scene "$scene" --estimator "$estimator" --seed "$seed" \
      --trajectory sine --amplitude-um 1 --period-s 5 --duration-s 200 --lock --latency \
      --busy-poll-us "$BUSY_POLL_US" --json > "$file"
    python3 - "$file" "$run" "$scene" "$estimator" <<'PY'
import json, sys
path, run, scene, estimator = sys.argv[1:]
l = json.load(open(path))["summary"]["latency"]
stages = " ".join(f'{s["stage"]} {s["median_us"]:.1f}' for s in l["stages"])
spread = lambda s: f'{s["median_us"]:.1f} / {s["p99_us"]:.1f} / {s["max_us"]:.1f}' if s else "-"
print(f"run {run} {scene} {estimator} ({l['frames']} frames): {stages}")
print(f"  frame -> ack {spread(l['to_ack'])}; frame -> piezo applied {spread(l['applied'])} (median / p99 / max, us)")
PY
  done
done
