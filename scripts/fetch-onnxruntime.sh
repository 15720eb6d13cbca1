#!/usr/bin/env bash
# Fetches ONNX Runtime 1.31.1's shared library for `zfocus --backend onnxruntime`
# (builds with `--features onnxruntime`) into target/onnxruntime/ ($CARGO_TARGET_DIR's,
# when it is set), where zfocus looks for it (beside target/debug/ and target/release/). The library ships inside the
# `onnxruntime` wheel on PyPI; a wheel is a zip, so no Python packages are installed.
# Usage: bash scripts/fetch-onnxruntime.sh [DEST_DIR]
set -euo pipefail
cd "$(dirname "$0")/.."
dest="${1:-${CARGO_TARGET_DIR:-target}/onnxruntime}"
lib="libonnxruntime.so.1.31.1"
if [ -f "$dest/$lib" ]; then
    echo "$dest/$lib is already there"
    exit 0
fi
mkdir -p "$dest"
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
python3 -m pip download --quiet --no-deps --only-binary=:all: \
    --python-version 3.11 --platform manylinux_2_27_x86_64 --platform manylinux_2_28_x86_64 \
    onnxruntime==1.31.1 -d "$tmp"
wheel="$(ls "$tmp"/onnxruntime-1.31.1-*.whl)"
python3 - "$wheel" "$dest/$lib" "$lib" <<'PY'
import sys, zipfile, shutil
wheel, out, name = sys.argv[1:]
with zipfile.ZipFile(wheel) as z:
    member = next(m for m in z.namelist() if m.endswith("capi/" + name))
    with z.open(member) as src, open(out, "wb") as dst:
        shutil.copyfileobj(src, dst)
PY
echo "wrote $dest/$lib"
