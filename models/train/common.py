"""What every zfocus training script shares: the preprocessing the Rust side
re-implements (`preprocess`), loading a `zfocus sim dataset` folder, the networks'
building blocks, classification metrics, ONNX export and its checks, and timing.

Nothing in the Rust build or tests imports this; it needs torch, onnx, onnxruntime,
numpy and pillow (see models/README.md).
"""

from __future__ import annotations

import csv
import hashlib
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

# ---------------------------------------------------------------------------
# Preprocessing: the contract with `zfocus classify` (models/README.md).
# ---------------------------------------------------------------------------

PIPETTE_CROP = (800, 800)
PIPETTE_BLOCK = 8
ROBOT_CROP = (250, 250)
ROBOT_BLOCK = 5


def preprocess(gray_u8: np.ndarray, crop=(800, 800), block: int = 8) -> np.ndarray:
    """One 8-bit gray frame [H0, W0] -> the network input [ch/block, cw/block], f32.

    1. Values 0..255 as floats (f64 here).
    2. The central crop of crop = [ch, cw] pixels, top-left corner at
       ((H0 - ch) // 2, (W0 - cw) // 2).
    3. The plain mean of each non-overlapping block x block square.
    4. Paper 1, eq. 12: subtract the mean of that small image, divide by 128.
    5. Cast to f32.
    """
    img = np.asarray(gray_u8)
    if img.ndim != 2:
        raise ValueError(f"expected a 2-D gray frame, got shape {img.shape}")
    ch, cw = crop
    h0, w0 = img.shape
    if ch > h0 or cw > w0 or ch % block or cw % block:
        raise ValueError(f"crop {crop} / block {block} do not fit a {img.shape} frame")
    top, left = (h0 - ch) // 2, (w0 - cw) // 2
    x = img[top : top + ch, left : left + cw].astype(np.float64)
    x = x.reshape(ch // block, block, cw // block, block).mean(axis=(1, 3))
    x = (x - x.mean()) / 128.0
    return x.astype(np.float32)


def preprocess_batch(frames_u8: np.ndarray, crop, block: int) -> np.ndarray:
    """[N, H0, W0] u8 (or float 0..255) -> [N, 1, h, w] f32; the same arithmetic as
    `preprocess`, vectorised (tested equal to it in `self_check`)."""
    f = np.asarray(frames_u8)
    if len(f) > 64:  # in chunks: 2700 pipette frames in f64 would take 14 GB
        return np.concatenate([preprocess_batch(f[s : s + 64], crop, block) for s in range(0, len(f), 64)])
    n, h0, w0 = f.shape
    ch, cw = crop
    top, left = (h0 - ch) // 2, (w0 - cw) // 2
    x = f[:, top : top + ch, left : left + cw].astype(np.float64)
    x = x.reshape(n, ch // block, block, cw // block, block).mean(axis=(2, 4))
    x = (x - x.mean(axis=(1, 2), keepdims=True)) / 128.0
    return x.astype(np.float32)[:, None]


def read_gray_png(path) -> np.ndarray:
    """An 8-bit gray PNG as a u8 array [H, W]."""
    im = Image.open(path)
    if im.mode != "L":
        raise ValueError(f"{path}: expected an 8-bit gray PNG, got mode {im.mode}")
    return np.asarray(im, dtype=np.uint8)


# ---------------------------------------------------------------------------
# Data sets written by `zfocus sim dataset`.
# ---------------------------------------------------------------------------


@dataclass
class Dataset:
    """A `zfocus sim dataset` folder, read into memory."""

    folder: Path
    files: list
    frames: np.ndarray  # [N, H0, W0] u8, the raw frames
    labels: dict  # column name -> np.ndarray (numbers) or list (file)

    def __len__(self):
        return len(self.files)

    def subset(self, idx) -> "Dataset":
        idx = np.asarray(idx)
        return Dataset(
            self.folder,
            [self.files[i] for i in idx],
            self.frames[idx],
            {k: v[idx] for k, v in self.labels.items()},
        )


def load_dataset(folder) -> Dataset:
    """Reads labels.csv and every PNG it names (rows in file order). The raw frames are
    cached beside the data as frames.npy (outside the repository)."""
    folder = Path(folder)
    with open(folder / "labels.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    files = [r["file"] for r in rows]
    labels = {}
    for k in rows[0].keys():
        if k == "file":
            continue
        labels[k] = np.array([float(r[k]) for r in rows])
    labels["class"] = labels["class"].astype(np.int64)
    cache = folder / "frames.npy"
    key = hashlib.sha1("\n".join(files).encode()).hexdigest()
    if cache.exists() and (folder / "frames.key").read_text() == key:
        frames = np.load(cache)
    else:
        frames = np.stack([read_gray_png(folder / fn) for fn in files])
        np.save(cache, frames)
        (folder / "frames.key").write_text(key)
    return Dataset(folder, files, frames, labels)


def class_of(values: np.ndarray, centres) -> np.ndarray:
    """The index of the nearest class centre for each value."""
    c = np.asarray(centres, dtype=np.float64)
    return np.abs(np.asarray(values)[:, None] - c[None, :]).argmin(axis=1)


def circular_class_of(values_deg: np.ndarray, width_deg: float, period_deg: float) -> np.ndarray:
    """Yaw class: round(yaw / width) modulo period / width (centres 0, width, ...)."""
    k = int(round(period_deg / width_deg))
    return np.mod(np.round(np.asarray(values_deg) / width_deg).astype(np.int64), k)


# ---------------------------------------------------------------------------
# Metrics.
# ---------------------------------------------------------------------------


def confusion(y_true, y_pred, k: int) -> np.ndarray:
    """[k, k] counts: rows the true class, columns the predicted one."""
    m = np.zeros((k, k), dtype=np.int64)
    np.add.at(m, (np.asarray(y_true), np.asarray(y_pred)), 1)
    return m


def metrics(y_true, y_pred, k: int, circular: bool = False) -> dict:
    """Accuracy, per-class precision / recall / F1, the confusion matrix, and how many
    errors are not to an adjacent class (circular: neighbours wrap around)."""
    y_true = np.asarray(y_true)
    y_pred = np.asarray(y_pred)
    m = confusion(y_true, y_pred, k)
    tp = np.diag(m).astype(np.float64)
    pred = m.sum(axis=0).astype(np.float64)
    true = m.sum(axis=1).astype(np.float64)
    precision = np.divide(tp, pred, out=np.zeros(k), where=pred > 0)
    recall = np.divide(tp, true, out=np.zeros(k), where=true > 0)
    f1 = np.divide(
        2 * precision * recall, precision + recall, out=np.zeros(k), where=precision + recall > 0
    )
    d = np.abs(y_true - y_pred)
    if circular:
        d = np.minimum(d, k - d)
    errors = int((d > 0).sum())
    return {
        "n": int(len(y_true)),
        "accuracy": float((d == 0).mean()),
        "errors": errors,
        "non_adjacent_errors": int((d > 1).sum()),
        "precision": precision.tolist(),
        "recall": recall.tolist(),
        "f1": f1.tolist(),
        "confusion": m.tolist(),
    }


def metrics_markdown(m: dict, names) -> str:
    """A per-class P/R/F1 table and the confusion matrix, as Markdown."""
    out = [
        f"Accuracy **{100 * m['accuracy']:.2f}%** ({m['n'] - m['errors']} / {m['n']}); "
        f"errors {m['errors']}, of which not to an adjacent class: {m['non_adjacent_errors']}.",
        "",
        "| class | precision | recall | F1 | images |",
        "|---|---|---|---|---|",
    ]
    conf = np.array(m["confusion"])
    for i, n in enumerate(names):
        out.append(
            f"| {n} | {m['precision'][i]:.4f} | {m['recall'][i]:.4f} | {m['f1'][i]:.4f} | {conf[i].sum()} |"
        )
    out += ["", "Confusion matrix (rows: true class, columns: predicted):", ""]
    out.append("| true \\ pred | " + " | ".join(str(n) for n in names) + " |")
    out.append("|---" * (len(names) + 1) + "|")
    for i, n in enumerate(names):
        out.append(f"| **{n}** | " + " | ".join(str(v) for v in conf[i]) + " |")
    return "\n".join(out)


# ---------------------------------------------------------------------------
# Torch: determinism, blocks, training helpers.
# ---------------------------------------------------------------------------


def torch_setup(seed: int):
    """Fixed seeds, deterministic kernels, 1 thread by default (ZFOCUS_TORCH_THREADS):
    on a shared, oversubscribed 2-core machine two spinning OpenMP threads trained 5x
    slower than one."""
    import random

    import torch

    torch.set_num_threads(int(os.environ.get("ZFOCUS_TORCH_THREADS", "1")))
    torch.manual_seed(seed)
    np.random.seed(seed)
    random.seed(seed)
    torch.use_deterministic_algorithms(True)
    return torch


def basic_block(cin: int, cout: int, stride: int):
    """A ResNet basic block (two 3x3 convolutions, BN, identity or 1x1 projection)."""
    import torch.nn as nn

    class BasicBlock(nn.Module):
        def __init__(self):
            super().__init__()
            self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
            self.bn1 = nn.BatchNorm2d(cout)
            self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
            self.bn2 = nn.BatchNorm2d(cout)
            self.relu = nn.ReLU(inplace=True)
            self.short = None
            if stride != 1 or cin != cout:
                self.short = nn.Sequential(
                    nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout)
                )

        def forward(self, x):
            y = self.relu(self.bn1(self.conv1(x)))
            y = self.bn2(self.conv2(y))
            s = x if self.short is None else self.short(x)
            return self.relu(y + s)

    return BasicBlock()


def param_count(model) -> int:
    return int(sum(p.numel() for p in model.parameters()))


# ---------------------------------------------------------------------------
# ONNX export, checks, timing, golden vectors.
# ---------------------------------------------------------------------------


def export_onnx(model, path, example: np.ndarray, output_names):
    """Opset 17, one file (TorchScript exporter, no external data), dynamic batch."""
    import onnx
    import torch

    model.eval()
    x = torch.from_numpy(example)
    dyn = {"input": {0: "N"}}
    for o in output_names:
        dyn[o] = {0: "N"}
    torch.onnx.export(
        model,
        (x,),
        str(path),
        input_names=["input"],
        output_names=list(output_names),
        dynamic_axes=dyn,
        opset_version=17,
        dynamo=False,
    )
    m = onnx.load(str(path))
    onnx.checker.check_model(m)
    for init in m.graph.initializer:
        if init.data_location == onnx.TensorProto.EXTERNAL:
            raise RuntimeError(f"{path}: external data in the export")
    return path


def check_onnx(model, path, x: np.ndarray, output_names, tol: float = 1e-4) -> float:
    """The largest |onnxruntime - torch| over the outputs for inputs x; raises above tol."""
    import onnxruntime as ort
    import torch

    model.eval()
    with torch.no_grad():
        ref = model(torch.from_numpy(x))
    if not isinstance(ref, (tuple, list)):
        ref = (ref,)
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    got = sess.run(list(output_names), {"input": x})
    err = max(float(np.abs(g - r.numpy()).max()) for g, r in zip(got, ref))
    if err > tol:
        raise RuntimeError(f"{path}: onnxruntime differs from torch by {err}")
    return err


def ort_session(path, threads: int = 1):
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


def time_ort(path, frame_u8: np.ndarray, crop, block, repeats: int = 300) -> dict:
    """ms per frame at batch 1 on onnxruntime with one intra-op thread: the network
    alone, and preprocessing (numpy) + network. Median of `repeats` runs."""
    sess = ort_session(path, 1)
    names = [o.name for o in sess.get_outputs()]
    x = preprocess(frame_u8, crop, block)[None, None]
    for _ in range(20):
        sess.run(names, {"input": x})
    net, full = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        sess.run(names, {"input": x})
        net.append(time.perf_counter() - t0)
    for _ in range(repeats // 3):
        t0 = time.perf_counter()
        y = preprocess(frame_u8, crop, block)[None, None]
        sess.run(names, {"input": y})
        full.append(time.perf_counter() - t0)
    return {
        "net_ms": 1e3 * float(np.median(net)),
        "with_preprocess_ms": 1e3 * float(np.median(full)),
    }


def write_golden(path_onnx, pngs, crop, block, out_json, model_name):
    """Golden vectors for the Rust tests: for each PNG the input checksum (sum, sum of
    squares, in f64 over the f32 tensor) and onnxruntime's logits per head."""
    sess = ort_session(path_onnx, 1)
    names = [o.name for o in sess.get_outputs()]
    cases = []
    for p in pngs:
        x = preprocess(read_gray_png(p), crop, block)
        logits = sess.run(names, {"input": x[None, None]})
        x64 = x.astype(np.float64)
        cases.append(
            {
                "file": Path(p).name,
                "input_shape": [1, 1, *x.shape],
                "input_sum": float(x64.sum()),
                "input_sum_sq": float((x64 * x64).sum()),
                "logits": {n: [float(v) for v in l[0]] for n, l in zip(names, logits)},
            }
        )
    doc = {
        "model": model_name,
        "onnx": Path(path_onnx).name,
        "tolerance": 1e-4,
        "note": "input_sum and input_sum_sq: f64 sums over the f32 input tensor after preprocessing",
        "cases": cases,
    }
    Path(out_json).write_text(json.dumps(doc, indent=2) + "\n")


def write_metadata(path_json, name, scene, frame, hw, crop, block, heads):
    """The `<model>.json` the Rust side reads (models/README.md). `frame`: the
    [height, width] of the training frames, which the Rust side requires of its input."""
    doc = {
        "name": name,
        "scene": scene,
        "input": {
            "name": "input",
            "channels": 1,
            "height": hw[0],
            "width": hw[1],
            "frame": [int(frame[0]), int(frame[1])],
            "crop": list(crop),
            "block": block,
            "normalise": "eq12",
        },
        "heads": heads,
    }
    Path(path_json).write_text(json.dumps(doc, indent=2) + "\n")


def self_check():
    """preprocess and preprocess_batch agree; eq. 12 leaves a zero-mean image."""
    rng = np.random.default_rng(0)
    f = rng.integers(0, 256, size=(3, 256, 256), dtype=np.uint8)
    b = preprocess_batch(f, ROBOT_CROP, ROBOT_BLOCK)
    for i in range(3):
        one = preprocess(f[i], ROBOT_CROP, ROBOT_BLOCK)
        assert one.shape == (50, 50)
        assert np.array_equal(one, b[i, 0])
        assert abs(float(one.astype(np.float64).mean())) < 1e-6


if __name__ == "__main__":
    self_check()
    print("common.py self-check ok")


# ---------------------------------------------------------------------------
# A small training loop shared by the scripts.
# ---------------------------------------------------------------------------


def fit(model, x, targets: dict, loss_fn, epochs: int, lr: float, batch: int, seed: int,
        params=None, augment=None, log=print):
    """Adam with a one-cycle learning rate; deterministic batch order from `seed`.

    x: [N, ...] f32 numpy (preprocessed unless `augment` maps a raw batch to inputs);
    targets: name -> [N] int64 numpy; loss_fn(outputs, targets_batch, epoch) -> scalar.
    Returns the wall time in seconds.
    """
    import torch

    n = len(x)
    steps = epochs * ((n + batch - 1) // batch)
    params = list(model.parameters()) if params is None else list(params)
    # params may also be parameter groups (dicts with "params" and an own peak "lr").
    max_lr = [g.get("lr", lr) for g in params] if params and isinstance(params[0], dict) else lr
    opt = torch.optim.Adam(params, lr=lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=max_lr, total_steps=steps, pct_start=0.2)
    gen = np.random.default_rng(seed)
    t0 = time.perf_counter()
    ts = {k: torch.from_numpy(v) for k, v in targets.items()}
    for epoch in range(epochs):
        model.train()
        order = gen.permutation(n)
        total, count = 0.0, 0
        for s in range(0, n, batch):
            idx = order[s : s + batch]
            xb = x[idx]
            if augment is not None:
                xb = augment(xb, gen)
            xb = torch.from_numpy(np.ascontiguousarray(xb))
            tb = {k: v[idx] for k, v in ts.items()}
            out = model(xb)
            loss = loss_fn(out, tb, epoch)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            total += float(loss.detach()) * len(idx)
            count += len(idx)
        log(f"epoch {epoch + 1}/{epochs}: loss {total / count:.4f} ({time.perf_counter() - t0:.0f} s)")
    return time.perf_counter() - t0


def predict(model, x: np.ndarray, batch: int = 256):
    """Logits per output (a tuple, or one array) for preprocessed inputs x."""
    import torch

    model.eval()
    outs = []
    with torch.no_grad():
        for s in range(0, len(x), batch):
            o = model(torch.from_numpy(x[s : s + batch]))
            outs.append(o if isinstance(o, (tuple, list)) else (o,))
    return [np.concatenate([o[i].numpy() for o in outs]) for i in range(len(outs[0]))]
