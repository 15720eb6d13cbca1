#!/usr/bin/env bash
# Coverage-guided fuzzing of the frame decoder on the stable toolchain (libFuzzer with
# SanitizerCoverage; no AddressSanitizer, which needs nightly: the crate forbids unsafe code).
# Usage: bash protocol/fuzz/run.sh [SECONDS]   (default 30)
set -euo pipefail
cd "$(dirname "$0")"
seconds=${1:-30}
host=$(rustc -vV | sed -n 's/^host: //p')
export RUSTFLAGS="-Cpasses=sancov-module -Cllvm-args=-sanitizer-coverage-level=4 \
 -Cllvm-args=-sanitizer-coverage-inline-8bit-counters -Cllvm-args=-sanitizer-coverage-pc-table \
 -Cllvm-args=-sanitizer-coverage-trace-compares -Cdebug-assertions -Copt-level=2"
# --target keeps the flags off build scripts and proc macros.
CARGO_TARGET_DIR=target/cov cargo build --target "$host" --bin decode
mkdir -p corpus/decode
"target/cov/$host/debug/decode" -max_total_time="$seconds" -max_len=1024 corpus/decode
