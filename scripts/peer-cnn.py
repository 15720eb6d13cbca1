#!/usr/bin/env python3
"""The shipped CNNs through onnxruntime's Python API, timed, as a peer for zfocus's own.

For each model in models/ (pipette-depth, robot-a, robot-b) this loads the .onnx with
one intra-op and one inter-op thread (as zfocus's `--backend onnxruntime` does),
feeds it one input of the card's size at batch 1, and prints the median frames/s of
ROUNDS rounds (model only: no preprocessing, which is zfocus's to do). Run it beside
the Rust bench, one after the other, so the two see the same machine:

    cargo bench -p zfocus --features onnxruntime --bench cnn -- onnxruntime
    python3 scripts/peer-cnn.py [ROUNDS]

The input is the card's shape filled with a seeded normal (mean 0, sd 0.3: what eq. 12
gives a frame); the model's time does not depend on the values.

Needs: pip install onnxruntime==1.31.1 numpy (the version zfocus loads). Nothing in CI
runs this.
"""

import json
import pathlib
import sys
import time

import numpy as np
import onnxruntime as ort

ROOT = pathlib.Path(__file__).resolve().parent.parent / "models"
PER_ROUND = {"pipette-depth": 300, "robot-a": 1000, "robot-b": 1000}


def main() -> int:
    rounds = int(sys.argv[1]) if len(sys.argv) > 1 else 7
    if rounds < 1:
        print("ROUNDS must be at least 1", file=sys.stderr)
        return 2
    for name, per_round in PER_ROUND.items():
        onnx = ROOT / f"{name}.onnx"
        card = json.loads((ROOT / f"{name}.json").read_text())
        spec = card["input"]
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = 1
        opts.inter_op_num_threads = 1
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        session = ort.InferenceSession(str(onnx), opts, providers=["CPUExecutionProvider"])
        shape = (1, spec["channels"], spec["height"], spec["width"])
        x = (0.3 * np.random.default_rng(1).standard_normal(shape)).astype(np.float32)
        feed = {spec["name"]: x}
        for _ in range(20):
            session.run(None, feed)
        rates = []
        for _ in range(rounds):
            t = time.perf_counter()
            for _ in range(per_round):
                session.run(None, feed)
            rates.append(per_round / (time.perf_counter() - t))
        rates.sort()
        print(
            f"{name:14} onnxruntime {ort.__version__} (Python, model only) "
            f"{rates[len(rates) // 2]:7.0f} frames/s median "
            f"(min {rates[0]:.0f}, max {rates[-1]:.0f}; {rounds} rounds of {per_round}, "
            f"batch 1, 1 thread)"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
