#!/usr/bin/env bash
# Paper 1's Table 2 on the simulated rig: depth RMSE of the GPR, the CNN and the hybrid
# (GPR-CNN, Fig. 5) on the same robot-a trajectories, each through the controller's
# Kalman filter (`zfocus track --compare`). One run per seed, each with its own off-grid
# out-of-plane pose (the robot is never exactly at a calibrated pose); prints every run
# and the medians.
#
#   scripts/bench-hybrid.sh [ZFOCUS] [extra track flags...]
#
# ZFOCUS defaults to target/debug/zfocus. The pose-keyed GPR set is cached in
# ${GPR_SET:-target/bench-hybrid-gpr.json} (poses missing from it are calibrated on the
# simulated rig, once).
set -euo pipefail
cd "$(dirname "$0")/.."
ZFOCUS=${1:-target/debug/zfocus}
shift || true
SET=${GPR_SET:-target/bench-hybrid-gpr.json}
# seed pitch roll
RUNS="1 7 -4
2 -13 6
3 3 14
4 -6 -8
5 16 2
6 -3 5
7 12 -15
8 -17 -2
9 9 9"
out=$(mktemp)
while read -r seed pitch roll; do
  "$ZFOCUS" track --sim --scene robot-a --trajectory sine --amplitude-um 3 --period-s 10 \
    --duration-s 10 --process-noise 1e9 --pitch-deg "$pitch" --roll-deg "$roll" \
    --seed "$seed" --compare --gpr-set "$SET" --json "$@" \
    | python3 -c 'import json,sys; d=json.load(sys.stdin); print(json.dumps(d))' >> "$out"
done <<< "$RUNS"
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
wins = sum(h < c < g for g, c, h in zip(fused["gpr"], fused["cnn"], fused["hybrid"]))
print(f"hybrid < cnn < gpr (fused) in {wins} of {len(rows)} runs")
PY
rm -f "$out"
