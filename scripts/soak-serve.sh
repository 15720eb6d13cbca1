#!/usr/bin/env bash
# Soak of `zfocus serve --sim` (issue 21): the lock on, a viewer connected, 1 % of the
# link's bytes corrupted, for SECONDS (default 1800). Stops by itself and prints one
# summary; exits 1 if the lock was lost, a frame was missed, the memory grew by more
# than 10 % after the first minute, or the service logged an error.
#
#   bash scripts/soak-serve.sh [SECONDS]
# Needs release builds of the binary and the telemetry client:
#   cargo build --release -p zfocus --bin zfocus --example serve_telemetry
set -euo pipefail
cd "$(dirname "$0")/.."
seconds="${1:-1800}"
target="${CARGO_TARGET_DIR:-target}"
zfocus="$target/release/zfocus"
client="$target/release/examples/serve_telemetry"
for f in "$zfocus" "$client"; do
    [ -x "$f" ] || { echo "missing $f: cargo build --release -p zfocus --bin zfocus --example serve_telemetry" >&2; exit 2; }
done
work="$(mktemp -d)"
cleanup() { [ -n "${serve_pid:-}" ] && kill "$serve_pid" 2>/dev/null; rm -rf "$work"; }
trap cleanup EXIT

"$zfocus" serve --sim --listen 127.0.0.1:0 --corrupt 0.01 --seed 7 >"$work/out" 2>"$work/log" &
serve_pid=$!
for _ in $(seq 1 600); do
    grep -q '^http://' "$work/out" 2>/dev/null && break
    kill -0 "$serve_pid" 2>/dev/null || { cat "$work/log" >&2; exit 1; }
    sleep 0.1
done
url="$(head -1 "$work/out")"; address="${url#http://}"; address="${address%/}"
key="$(curl -sf -X POST -d '{"name":"soak"}' "${url}api/control" | python3 -c 'import json,sys; print(json.load(sys.stdin)["control"])')"
curl -sf -X POST -H "X-Zfocus-Control: $key" -d '{"on": true, "target_um": 0.0}' "${url}api/lock" >/dev/null
sleep 2   # to Locked

"$client" "$address" "$seconds" >"$work/viewer.json" &
client_pid=$!
rss() { awk '/^VmRSS/ {print $2}' "/proc/$serve_pid/status"; }
sleep 60
rss_first="$(rss)"; rss_max="$rss_first"
while kill -0 "$client_pid" 2>/dev/null; do
    sleep 10
    r="$(rss)"; [ "$r" -gt "$rss_max" ] && rss_max="$r"
    # Keep the control lease alive, as an operator's page would.
    curl -sf -H "X-Zfocus-Control: $key" "${url}api/status" >/dev/null || true
done
wait "$client_pid"
status="$(curl -sf "${url}api/status")"
kill -TERM "$serve_pid"; wait "$serve_pid" && code=0 || code=$?
serve_pid=""
python3 - "$work/viewer.json" "$rss_first" "$rss_max" "$code" "$work/log" "$status" <<'PY'
import json, sys
viewer = json.load(open(sys.argv[1]))
first, peak, code = int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
log = open(sys.argv[5]).read()
status = json.loads(sys.argv[6])
problems = ("error", "event FrameFailed", "event JobFailed", "event Fault", "event WatchdogStop",
            "event FocusLost", "event Lagged")
errors = [l for l in log.splitlines() if any(p in l for p in problems)]
growth = (peak - first) / first
summary = {
    "seconds": viewer["seconds"], "frames_received": viewer["frames_received"],
    "missed": viewer["missed"], "latency_ms_median": viewer["latency_ms_median"],
    "latency_ms_p99": viewer["latency_ms_p99"], "live_frames_per_s": viewer["live_frames_per_s"],
    "lock_losses": viewer["lock_losses"],
    "frames_out_of_lock": viewer["frames_out_of_lock_after_locking"],
    "retransmissions": status["link"]["retransmissions"], "crc_errors": status["link"]["crc_errors"],
    "rss_kib_after_1_min": first, "rss_kib_peak": peak, "rss_growth": round(growth, 4),
    "exit_code": code, "log_errors": errors, "final_lock": status["lock"],
}
print(json.dumps(summary, indent=1))
ok = (viewer["lock_losses"] == 0 and viewer["missed"] == 0 and growth <= 0.10
      and not errors and code == 143 and status["lock"] == "Locked")
sys.exit(0 if ok else 1)
PY
