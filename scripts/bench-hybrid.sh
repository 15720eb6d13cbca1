#!/usr/bin/env bash
# Paper 1's Table 2 on the simulated rig: depth RMSE of the GPR, the CNN and the hybrid
# (GPR-CNN, Fig. 5) on the same robot-a trajectories, each through the controller's
# Kalman filter (`zfocus track --compare`). One run per seed, each with its own off-grid
# out-of-plane pose (the robot is never exactly at a calibrated pose); prints every run
# and the medians.
#
#   scripts/bench-hybrid.sh [ZFOCUS] [extra track flags...]
#   scripts/bench-hybrid.sh [ZFOCUS] --tune [extra track flags...]
#
# --tune chooses `--increment-sigma-scale` and `--increment-gate` together on runs of
# their own (other seeds, other poses): for each pair it prints the median fused hybrid
# RMSE over the tuning runs, the lowest, and the choice: of the pairs within 1 % of the
# lowest, the smallest scale, then the widest gate (both ways the hybrid trusts its GPR
# increments more; the other way it tends to the CNN alone). The benchmark's runs are
# never used to choose them.
#
# ZFOCUS defaults to target/debug/zfocus. The pose-keyed GPR set is cached in
# ${GPR_SET:-target/bench-hybrid-gpr.json} (poses missing from it are calibrated on the
# simulated rig, once).
set -euo pipefail
cd "$(dirname "$0")/.."
ZFOCUS=${1:-target/debug/zfocus}
shift || true
TUNE=0
if [[ "${1:-}" == "--tune" ]]; then
  TUNE=1
  shift
fi
SET=${GPR_SET:-target/bench-hybrid-gpr.json}
# seed pitch roll
BENCH="1 7 -4
2 -13 6
3 3 14
4 -6 -8
5 16 2
6 -3 5
7 12 -15
8 -17 -2
9 9 9"
TUNING="21 -8 3
22 4 -12
23 14 7
24 -2 -16
25 -15 12"
SCALES="1 2 3 4"
GATES="none 0.5 0.75 1 1.5 2"

# runs RUNS FLAGS... -> one JSON line per run on stdout
runs() {
  local table=$1
  shift
  while read -r seed pitch roll; do
    "$ZFOCUS" track --sim --scene robot-a --trajectory sine --amplitude-um 3 --period-s 10 \
      --duration-s 10 --process-noise 1e9 --pitch-deg "$pitch" --roll-deg "$roll" \
      --seed "$seed" --compare --gpr-set "$SET" --json "$@" \
      | python3 -c 'import json,sys; print(json.dumps(json.load(sys.stdin)))'
  done <<< "$table"
}

if [[ $TUNE == 1 ]]; then
  out=$(mktemp)
  for k in $SCALES; do
    for g in $GATES; do
      runs "$TUNING" --increment-sigma-scale "$k" --increment-gate "$g" "$@" \
        | python3 -c '
import json, statistics, sys
h = [next(f for f in json.loads(l)["summary"]["compare"] if f["estimator"] == "hybrid")["fused_rmse_um"] for l in sys.stdin]
print(sys.argv[1], sys.argv[2], statistics.median(h), " ".join(f"{x:.4f}" for x in h))' "$k" "$g" >> "$out"
    done
  done
  python3 - "$out" <<'PY'
import math, sys
rows = [l.split() for l in open(sys.argv[1])]
print(f"{'scale':>6} {'gate':>5} | {'median hybrid':>13} | runs")
for r in rows:
    print(f"{r[0]:>6} {r[1]:>5} | {float(r[2]):13.4f} | {' '.join(r[3:])}")
best = min(rows, key=lambda r: float(r[2]))
print(f"lowest median on the tuning runs: scale {best[0]}, gate {best[1]} ({float(best[2]):.4f} um)")
# Within 1 % of the lowest: the smallest scale, then the widest gate (none is widest).
near = [r for r in rows if float(r[2]) <= 1.01 * float(best[2])]
width = lambda g: math.inf if g == "none" else float(g)
pick = min(near, key=lambda r: (float(r[0]), -width(r[1])))
print(f"chosen (within 1 % of it: smallest scale, then widest gate): --increment-sigma-scale {pick[0]} --increment-gate {pick[1]} ({float(pick[2]):.4f} um)")
PY
  rm -f "$out"
  exit 0
fi

out=$(mktemp)
runs "$BENCH" "$@" >> "$out"
python3 - "$out" <<'PY'
import json, statistics, sys
rows = [json.loads(l) for l in open(sys.argv[1])]
print(f"{'seed':>4} {'pitch':>6} {'roll':>5} | {'gpr raw':>8} {'gpr':>7} | {'cnn raw':>8} {'cnn':>7} | {'hybrid':>7}")
fused = {"gpr": [], "cnn": [], "hybrid": []}
raw = {"gpr": [], "cnn": []}
for r in rows:
    a = r["args"]
    c = {f["estimator"]: f for f in r["summary"]["compare"]}
    for k in fused:
        fused[k].append(c[k]["fused_rmse_um"])
    for k in raw:
        raw[k].append(c[k]["raw_rmse_um"])
    print(f"{a['seed']:>4} {a['pitch_deg']:>6} {a['roll_deg']:>5} | {c['gpr']['raw_rmse_um']:8.4f} {c['gpr']['fused_rmse_um']:7.4f} | "
          f"{c['cnn']['raw_rmse_um']:8.4f} {c['cnn']['fused_rmse_um']:7.4f} | {c['hybrid']['fused_rmse_um']:7.4f}")
m = statistics.median
print(f"{'median':>17} | {m(raw['gpr']):8.4f} {m(fused['gpr']):7.4f} | {m(raw['cnn']):8.4f} {m(fused['cnn']):7.4f} | {m(fused['hybrid']):7.4f}")
pooled = {k: (sum(x * x for x in v) / len(v)) ** 0.5 for k, v in fused.items()}
print(f"{'pooled RMSE':>17} | {'':8} {pooled['gpr']:7.4f} | {'':8} {pooled['cnn']:7.4f} | {pooled['hybrid']:7.4f}")
order = m(fused["hybrid"]) < m(fused["cnn"]) < m(fused["gpr"])
print(f"medians: hybrid < cnn < gpr: {'yes' if order else 'no'}")
g, c, h = fused["gpr"], fused["cnn"], fused["hybrid"]
print(f"per run: hybrid < cnn in {sum(a < b for a, b in zip(h, c))} of {len(rows)}, "
      f"cnn < gpr in {sum(a < b for a, b in zip(c, g))}, "
      f"hybrid < cnn < gpr in {sum(a < b < d for a, b, d in zip(h, c, g))}")
PY
rm -f "$out"
