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


STEMS = {"4s4": (4, 4), "4s2": (4, 2), "2s2": (2, 2)}  # kernel, stride


def make_net(stem: str = "4s4", widths=(24, 32, 64), aux_reg: bool = False):
    """stem: "4s4" (default, 100 -> 25 px), "4s2" (-> 49 px) or "2s2" (-> 50 px); the
    finer stems keep more of the input's resolution (the depth cue is the blur of the
    pipette's edges, a few input pixels wide) at about 3-4x the multiply-adds.
    widths: stem, first and second block channels (the 1x1 pooling convolution has the
    second block's width). aux_reg: an extra linear output of the defocus in class
    widths from the same pooled features, used only as a training loss term (see
    `aux_loss`); in eval mode (export, tests) forward returns the 9 logits alone, so
    the ONNX graph has the one output `depth` either way."""
    import torch.nn as nn

    k, st = STEMS[stem]
    c0, c1, c2 = widths

    class PipetteNet(nn.Module):
        """A small ResNet: a k x k stride-s convolution stem (default 4x4 stride 4, 24
        channels, 25 px), two basic blocks (default 32, 64 channels; 13 -> 7 px), a 1x1
        "pooling" convolution and global average pooling, one linear layer of 9 logits."""

        def __init__(self):
            super().__init__()
            # A 4x4 stride-4 stem (100 -> 25 px): on 2 shared cores, full-resolution
            # feature maps cost most of the training time for little gain.
            self.stem = nn.Sequential(
                nn.Conv2d(1, c0, k, st, 0, bias=False),
                nn.BatchNorm2d(c0),
                nn.ReLU(inplace=True),
            )
            self.layers = nn.Sequential(
                common.basic_block(c0, c1, 2),
                common.basic_block(c1, c2, 2),
            )
            self.pool = nn.Sequential(
                nn.Conv2d(c2, c2, 1, bias=False),
                nn.BatchNorm2d(c2),
                nn.ReLU(inplace=True),
                nn.AdaptiveAvgPool2d(1),
                nn.Flatten(),
            )
            self.depth = nn.Linear(c2, len(CENTRES_UM))
            self.reg = nn.Linear(c2, 1) if aux_reg else None

        def forward(self, x):
            f = self.pool(self.layers(self.stem(x)))
            if self.training and self.reg is not None:
                return self.depth(f), self.reg(f)[:, 0]
            return self.depth(f)

    return PipetteNet()


def aux_loss(reg, defocus_units, beta: float):
    """Smooth-L1 between the auxiliary regression output and the true defocus in class
    widths (defocus_um / 30, -4.5 .. 4.5). The classes cut a continuous quantity, and
    the test errors sit within a few um of the class boundaries; cross-entropy (or
    WLoss) only says which side of a boundary an image is on, whereas the regression
    term asks the shared features to order images by their depth inside a class too,
    so that the boundaries fall at the right depths. beta (in class widths) is where
    smooth-L1 turns from quadratic to linear: small, so that errors of a few um still
    get a gradient of full size. A training-only head (not exported)."""
    import torch.nn.functional as F

    return F.smooth_l1_loss(reg, defocus_units, beta=beta)


def count_macs(model, x) -> int:
    """Multiply-adds of the convolutions and linear layers of the exported (eval)
    graph for one input, from forward hooks."""
    import torch
    import torch.nn as nn

    total = [0]

    def hook(m, inp, out):
        if isinstance(m, nn.Conv2d):
            total[0] += out.numel() // out.shape[0] * (m.in_channels // m.groups) * m.kernel_size[0] * m.kernel_size[1]
        elif isinstance(m, nn.Linear):
            total[0] += out.numel() // out.shape[0] * m.in_features

    hs = [m.register_forward_hook(hook) for m in model.modules() if isinstance(m, (nn.Conv2d, nn.Linear))]
    model.eval()
    with torch.no_grad():
        model(torch.from_numpy(x[:1]))
    for h in hs:
        h.remove()
    return int(total[0])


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
    ap.add_argument("--aux-reg", type=float, default=0.0,
                    help="weight of an auxiliary smooth-L1 regression of defocus_um / 30 (training only; 0 = off)")
    ap.add_argument("--aux-beta", type=float, default=0.1,
                    help="smooth-L1 beta of --aux-reg, in class widths (0.1 = 3 um)")
    ap.add_argument("--stem", choices=sorted(STEMS), default="4s4", help="stem kernel and stride (make_net)")
    ap.add_argument("--widths", default="24,32,64", help="stem, block 1, block 2 channels")
    ap.add_argument("--val-frac", type=float, default=0.0,
                    help="hold out this fraction of the first training folder as a validation set "
                         "(to choose a recipe without the test sets; 0 = train on everything)")
    a = ap.parse_args()
    widths = tuple(int(v) for v in a.widths.split(","))

    torch = common.torch_setup(a.seed)
    import torch.nn.functional as F

    out = Path(a.out)
    (out / "train-results").mkdir(parents=True, exist_ok=True)
    crop, block = common.PIPETTE_CROP, common.PIPETTE_BLOCK
    trains = [common.load_dataset(f) for f in a.train]
    val = None
    if a.val_frac > 0:  # a fixed split of the first (uniform) training folder
        perm = np.random.default_rng(12345).permutation(len(trains[0]))
        nv = int(round(a.val_frac * len(perm)))
        val = trains[0].subset(np.sort(perm[:nv]))
        trains[0] = trains[0].subset(np.sort(perm[nv:]))
    x = np.concatenate([common.preprocess_batch(t.frames, crop, block) for t in trains])
    y = np.concatenate([t.labels["class"] for t in trains])
    print(f"train: {len(x)} images from {a.train}")
    targets = {"depth": y}
    if a.aux_reg > 0:
        targets["defocus"] = np.concatenate([t.labels["defocus_um"] for t in trains]).astype(np.float32) / WIDTH_UM

    model = make_net(a.stem, widths, a.aux_reg > 0)
    if a.loss == "wloss":
        cls_loss = lambda o, t: wloss(o, t)  # noqa: E731
    else:
        cls_loss = lambda o, t: F.cross_entropy(o, t)  # noqa: E731

    def loss_fn(o, t, e):
        if a.aux_reg > 0:
            logits, reg = o
            return cls_loss(logits, t["depth"]) + a.aux_reg * aux_loss(reg, t["defocus"], a.aux_beta)
        return cls_loss(o, t["depth"])

    train_s = common.fit(model, x, targets, loss_fn, a.epochs, a.lr, a.batch, a.seed)
    exported_params = common.param_count(model) - (common.param_count(model.reg) if model.reg is not None else 0)

    results = {
        "name": a.name,
        "loss": a.loss,
        "params": exported_params,
        "params_with_aux_head": common.param_count(model),
        "macs": count_macs(model, x),
        "stem": a.stem,
        "widths": list(widths),
        "aux_reg": a.aux_reg,
        "aux_beta": a.aux_beta,
        "train_images": int(len(x)),
        "train_folder": str(a.train[0]),
        "train_folders": [str(f) for f in a.train],
        "epochs": a.epochs,
        "lr": a.lr,
        "batch": a.batch,
        "torch_seed": a.seed,
        "train_s": train_s,
        "val_frac": a.val_frac,
        "tests": {},
    }
    if val is not None:
        xv = common.preprocess_batch(val.frames, crop, block)
        (logits,) = common.predict(model, xv)
        m = common.metrics(val.labels["class"], logits.argmax(1), len(CENTRES_UM))
        results["tests"]["val"] = m
        print(f"val ({len(xv)} images held out of {a.train[0]}): accuracy {100 * m['accuracy']:.2f}%, "
              f"errors {m['errors']}, non-adjacent {m['non_adjacent_errors']}")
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
        trains[0].frames[0].shape,
        (100, 100),
        crop,
        block,
        [{"output": "depth", "quantity": "depth_um", "centres": CENTRES_UM, "width": WIDTH_UM, "circular": None}],
    )
    (out / "train-results" / f"{a.name}.json").write_text(json.dumps(results, indent=1) + "\n")
    print(json.dumps({k: v for k, v in results.items() if k != "tests"}, indent=1))


if __name__ == "__main__":
    main()
