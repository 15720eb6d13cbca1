"""Paper 2: pipette depth classification into 9 classes (-120 .. +120 um every 30 um)
with a small ResNet, trained with WLoss (eqs. 2-3) or plain cross-entropy.

  python pipette.py --train DIR [DIR ...] --test DIR [--test-discrete DIR] --loss wloss|ce \
      --name pipette-depth --out models/

Writes <out>/<name>.onnx, <name>.json (the metadata the Rust side reads) and
<out>/train-results/<name>.json (metrics, timings) for the model card.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

import common

CENTRES_UM = [-120, -90, -60, -30, 0, 30, 60, 90, 120]
WIDTH_UM = 30.0


def make_net():
    import torch.nn as nn

    class PipetteNet(nn.Module):
        """A small ResNet: a 4x4 stride-4 convolution stem (24 channels, 25 px), two
        basic blocks (32, 64 channels; 13 -> 7 px), a 1x1 "pooling" convolution and
        global average pooling, one linear layer of 9 logits."""

        def __init__(self):
            super().__init__()
            # A 4x4 stride-4 stem (100 -> 25 px): on 2 shared cores, full-resolution
            # feature maps cost most of the training time for little gain.
            self.stem = nn.Sequential(
                nn.Conv2d(1, 24, 4, 4, 0, bias=False),
                nn.BatchNorm2d(24),
                nn.ReLU(inplace=True),
            )
            self.layers = nn.Sequential(
                common.basic_block(24, 32, 2),
                common.basic_block(32, 64, 2),
            )
            self.pool = nn.Sequential(
                nn.Conv2d(64, 64, 1, bias=False),
                nn.BatchNorm2d(64),
                nn.ReLU(inplace=True),
                nn.AdaptiveAvgPool2d(1),
                nn.Flatten(),
            )
            self.depth = nn.Linear(64, len(CENTRES_UM))

        def forward(self, x):
            return self.depth(self.pool(self.layers(self.stem(x))))

    return PipetteNet()


def wloss(logits, target):
    """Paper 2, eqs. 2-3: cross-entropy weighted per image by W = |L_i^2 - L_n^2| + 1,
    L_i the true and L_n the predicted (arg-max) label, as class numbers 1..9 (paper 2:
    -120 um is class 1, +120 um class 9). W is a weight, not differentiated through
    (the arg-max has no gradient)."""
    import torch
    import torch.nn.functional as F

    li = (target + 1).to(torch.float32)
    ln = (logits.detach().argmax(dim=1) + 1).to(torch.float32)
    w = (li * li - ln * ln).abs() + 1.0
    return (w * F.cross_entropy(logits, target, reduction="none")).mean()


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--train", required=True, nargs="+", help="one or more training folders (concatenated)")
    ap.add_argument("--test", required=True)
    ap.add_argument("--test-discrete", help="an extra test set at the class centres (--depth-jitter-um 0)")
    ap.add_argument("--loss", choices=["wloss", "ce"], required=True)
    ap.add_argument("--name", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--epochs", type=int, default=40)
    ap.add_argument("--lr", type=float, default=2e-3)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--seed", type=int, default=1)
    a = ap.parse_args()

    torch = common.torch_setup(a.seed)
    import torch.nn.functional as F

    out = Path(a.out)
    (out / "train-results").mkdir(parents=True, exist_ok=True)
    crop, block = common.PIPETTE_CROP, common.PIPETTE_BLOCK
    trains = [common.load_dataset(f) for f in a.train]
    x = np.concatenate([common.preprocess_batch(t.frames, crop, block) for t in trains])
    y = np.concatenate([t.labels["class"] for t in trains])
    print(f"train: {len(x)} images from {a.train}")

    model = make_net()
    if a.loss == "wloss":
        loss_fn = lambda o, t, e: wloss(o, t["depth"])  # noqa: E731
    else:
        loss_fn = lambda o, t, e: F.cross_entropy(o, t["depth"])  # noqa: E731
    train_s = common.fit(model, x, {"depth": y}, loss_fn, a.epochs, a.lr, a.batch, a.seed)

    results = {
        "name": a.name,
        "loss": a.loss,
        "params": common.param_count(model),
        "train_images": int(len(x)),
        "train_folder": str(a.train[0]),
        "train_folders": [str(f) for f in a.train],
        "epochs": a.epochs,
        "lr": a.lr,
        "batch": a.batch,
        "torch_seed": a.seed,
        "train_s": train_s,
        "tests": {},
    }
    for label, folder in [("uniform", a.test), ("discrete", a.test_discrete)]:
        if not folder:
            continue
        test = common.load_dataset(folder)
        xt = common.preprocess_batch(test.frames, crop, block)
        (logits,) = common.predict(model, xt)
        m = common.metrics(test.labels["class"], logits.argmax(1), len(CENTRES_UM))
        m["folder"] = str(folder)
        results["tests"][label] = m
        print(f"test {label}: accuracy {100 * m['accuracy']:.2f}%, errors {m['errors']}, non-adjacent {m['non_adjacent_errors']}")

    onnx_path = out / f"{a.name}.onnx"
    common.export_onnx(model, onnx_path, x[:2], ["depth"])
    results["onnx_max_abs_err"] = common.check_onnx(model, onnx_path, x[:64], ["depth"])
    results["onnx_bytes"] = onnx_path.stat().st_size
    results["timing"] = common.time_ort(onnx_path, trains[0].frames[0], crop, block)
    common.write_metadata(
        out / f"{a.name}.json",
        a.name,
        "pipette",
        (100, 100),
        crop,
        block,
        [{"output": "depth", "quantity": "depth_um", "centres": CENTRES_UM, "width": WIDTH_UM, "circular": None}],
    )
    (out / "train-results" / f"{a.name}.json").write_text(json.dumps(results, indent=1) + "\n")
    print(json.dumps({k: v for k, v in results.items() if k != "tests"}, indent=1))


if __name__ == "__main__":
    main()
