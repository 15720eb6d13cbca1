"""Paper 1: the multitask microrobot model (Hierarchical Semi-Supervised ResNet) and its
transfer to a second robot.

  # robot A from scratch: Hierarchy 1 (pitch, roll, depth level) on the yaw-0 pose
  # database, then Hierarchy 2 (planar rotation) on frozen convolutions, trained on
  # images rotated in software (self-generated labels)
  python robot.py a --train DIR --test DIR [--test-uniform DIR] [--test-yaw DIR] ...

  # robot B: robot A's convolutions frozen; pooling stage and heads fine-tuned on 20%
  # of B's data, then B's own Hierarchy 2 on the same frozen convolutions
  # (--unfreeze 1|2: the last one or two residual blocks fine-tuned too, at
  # --conv-lr-scale x the heads' rate; --augment-shift-px: random shifts in training)
  python robot.py b --base models/robot-a.pt --train DIR --test DIR ...

Writes <out>/<name>.onnx, <name>.json, <out>/train-results/<name>.json, and the torch
weights <data-dir>/<name>.pt (outside the repository; robot B starts from robot A's).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np

import common

DEPTH_CENTRES_UM = [float(z) for z in range(-5, 6)]  # 11 levels, 1 um apart
YAW_WIDTH_DEG = 5.0
YAW_PERIOD_DEG = {"robot-a": 90.0, "robot-b": 360.0}  # A is four-fold symmetric


def tilt_centres(max_tilt_deg: float):
    k = int(round(max_tilt_deg / 10.0))
    return [10.0 * i for i in range(-k, k + 1)]


ARCHS = {
    # The first shipped network: Hierarchy 2 reads the stem's 25 px map at full resolution.
    "full": {"widths": (16, 32, 64), "yaw_pool0": False, "h1_spatial": 0},
    # Faster (tract): the stem's map average-pooled to 13 px before the yaw head (a 2812-
    # instead of a 4636-input linear layer), and Hierarchy 1 also reads a spatial 1x1
    # squeeze of the last map (8 x 7 x 7) beside the global average (pitch is where the
    # robot's parts sit, which global pooling blurs); convolutions half as wide (8, 16, 32
    # channels: about a quarter of the multiply-adds).
    "fast": {"widths": (8, 16, 32), "yaw_pool0": True, "h1_spatial": 8},
    # The fast convolutions and Hierarchy 1, with the yaw head reading the stem's 25 px
    # map unpooled as "full" does (5 degrees is about one input pixel at an arm's end).
    # Same parameter names as "fast" outside the yaw head, so `--h2-from` a fast network.
    "fast-yaw25": {"widths": (8, 16, 32), "yaw_pool0": False, "h1_spatial": 8},
}


def make_net(n_tilt: int, n_depth: int, n_yaw: int, arch: str = "full"):
    import torch
    import torch.nn as nn

    class RobotNet(nn.Module):
        """Convolutions shared by both hierarchies (`stem`, `convs1`, `convs2`): a 2x2
        stride-2 stem (25 px),
        two ResNet basic blocks (32 and 64 channels; 13 and 7 px).

        Hierarchy 1, `pool1` (1x1 convolution, BN, ReLU, global average pooling) then
        linear heads `pitch`, `roll`, `depth`. Hierarchy 2, `pool2` (1x1 convolutions of
        the stem's and both blocks' maps to 4, 8 and 16 channels, BN, ReLU, kept spatial:
        where the arms point is the rotation) then a two-layer head `yaw`."""

        def __init__(self):
            super().__init__()
            cfg = ARCHS[arch]
            w0, w1, w2 = cfg["widths"]
            # A 2x2 stride-2 stem (50 -> 25 px): cheap to train on shared cores.
            self.stem = nn.Sequential(
                nn.Conv2d(1, w0, 2, 2, 0, bias=False),
                nn.BatchNorm2d(w0),
                nn.ReLU(inplace=True),
            )
            self.convs1 = common.basic_block(w0, w1, 2)
            self.convs2 = common.basic_block(w1, w2, 2)
            self.pool1 = nn.Sequential(
                nn.Conv2d(w2, 64, 1, bias=False),
                nn.BatchNorm2d(64),
                nn.ReLU(inplace=True),
                nn.AdaptiveAvgPool2d(1),
                nn.Flatten(),
            )
            hs = cfg["h1_spatial"]
            self.pool1s = None
            if hs:
                self.pool1s = nn.Sequential(
                    nn.Conv2d(w2, hs, 1, bias=False), nn.BatchNorm2d(hs), nn.ReLU(inplace=True), nn.Flatten()
                )
            n1 = 64 + hs * 7 * 7
            self.pitch = nn.Linear(n1, n_tilt)
            self.roll = nn.Linear(n1, n_tilt)
            self.depth = nn.Linear(n1, n_depth)
            # Hierarchy 2 reads all three maps (25, 13, 7 px): 5 degrees is about one
            # input pixel at the end of an arm, finer than the 7 px map alone resolves.
            def squeeze(cin, cout):
                return nn.Sequential(
                    nn.Conv2d(cin, cout, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True), nn.Flatten()
                )

            s0 = squeeze(w0, 4)
            n0 = 4 * 25 * 25
            if cfg["yaw_pool0"]:  # 25 -> 13 px, 3x3 windows, stride 2
                s0 = nn.Sequential(*list(s0)[:-1], nn.AvgPool2d(3, 2, 1), nn.Flatten())
                n0 = 4 * 13 * 13
            self.pool2 = nn.ModuleList([s0, squeeze(w1, 8), squeeze(w2, 16)])
            self.yaw = nn.Sequential(
                nn.Linear(n0 + 8 * 13 * 13 + 16 * 7 * 7, 64), nn.ReLU(inplace=True), nn.Linear(64, n_yaw)
            )

        def convs(self, x):
            """The frozen part for transfer and Hierarchy 2: the three maps."""
            f0 = self.stem(x)
            f1 = self.convs1(f0)
            return f0, f1, self.convs2(f1)

        def hierarchy1(self, f):
            p = self.pool1(f[-1])
            if self.pool1s is not None:
                p = torch.cat([p, self.pool1s(f[-1])], dim=1)
            return self.pitch(p), self.roll(p), self.depth(p)

        def hierarchy2(self, f):
            return self.yaw(torch.cat([pool(m) for pool, m in zip(self.pool2, f)], dim=1))

        def forward(self, x):
            f = self.convs(x)
            pitch, roll, depth = self.hierarchy1(f)
            return pitch, roll, depth, self.hierarchy2(f)

        def conv_parameters(self):
            return [p for m in (self.stem, self.convs1, self.convs2) for p in m.parameters()]

        def conv_eval(self):
            for m in (self.stem, self.convs1, self.convs2):
                m.eval()

    return RobotNet()


OUTPUTS = ["pitch", "roll", "depth", "yaw"]


def rotate_frames(frames_u8: np.ndarray, angles_deg: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Rotates raw frames [N, H, W] about their centre by angles_deg (positive:
    counter-clockwise on screen; the simulator's positive yaw turns the robot clockwise
    on screen, which `check_rotation_sign` finds at training time), bilinear, with a random sub-pixel shift of up to half a pixel
    so that every image, 0 degrees included, is resampled the same way. Borders:
    reflection (the robots sit in the middle of a plain background). Returns float
    0..255, which `preprocess_batch` takes like the u8 frames."""
    import torch
    import torch.nn.functional as F

    if len(frames_u8) > 256:  # in chunks, to bound the memory of the sampling grids
        return np.concatenate([rotate_frames(frames_u8[s : s + 256], angles_deg[s : s + 256], rng)
                               for s in range(0, len(frames_u8), 256)])
    n, h, w = frames_u8.shape
    x = torch.from_numpy(frames_u8.astype(np.float32))[:, None]
    a = torch.from_numpy(np.deg2rad(angles_deg).astype(np.float32))
    shift = torch.from_numpy(rng.uniform(-0.5, 0.5, size=(n, 2)).astype(np.float32))
    cos, sin = torch.cos(a), torch.sin(a)
    # grid_sample maps output coordinates to input ones (normalised, y down): an image
    # turned counter-clockwise on screen by a samples its input at R(-a) in y-down axes.
    theta = torch.zeros(n, 2, 3)
    theta[:, 0, 0] = cos
    theta[:, 0, 1] = -sin
    theta[:, 1, 0] = sin
    theta[:, 1, 1] = cos
    theta[:, 0, 2] = shift[:, 0] * 2.0 / w
    theta[:, 1, 2] = shift[:, 1] * 2.0 / h
    grid = F.affine_grid(theta, (n, 1, h, w), align_corners=False)
    y = F.grid_sample(x, grid, mode="bilinear", padding_mode="reflection", align_corners=False)
    return y[:, 0].numpy()


def check_rotation_sign(frame0: np.ndarray, frame_yaw: np.ndarray, yaw_deg: float) -> dict:
    """Which sign of software rotation turns the yaw-0 frame into the rendered yaw frame
    (correlation of the preprocessed images); training uses the sign that matches."""
    rng = np.random.default_rng(0)
    crop, block = common.ROBOT_CROP, common.ROBOT_BLOCK
    ref = common.preprocess(frame_yaw, crop, block).ravel()
    out = {}
    for sign in (+1, -1):
        r = rotate_frames(frame0[None], np.array([sign * yaw_deg]), rng)
        x = common.preprocess_batch(r, crop, block)[0, 0].ravel()
        out[sign] = float(np.corrcoef(ref, x)[0, 1])
    return out


def features(model, x: np.ndarray, batch: int = 256):
    """The three maps for inputs x, flattened side by side, as f16 (memory), and their
    shapes."""
    import torch

    model.eval()
    out, shapes = [], None
    with torch.no_grad():
        for s in range(0, len(x), batch):
            fs = model.convs(torch.from_numpy(x[s : s + batch]))
            shapes = [tuple(f.shape[1:]) for f in fs]
            out.append(np.concatenate([f.reshape(len(f), -1).numpy() for f in fs], axis=1).astype(np.float16))
    return np.concatenate(out), shapes


def fit_yaw(model, frames, rng, period, sign, epochs, seed, copies, lr=3e-3):
    """Hierarchy 2: the yaw head (pool2 + yaw) on frozen convolutions, from `copies`
    software rotations of every frame at 5-degree steps (plus a random multiple of the
    period, so robot A sees all of its four arms' positions). The convolutions' output
    is computed once, as they do not change."""
    import torch
    import torch.nn.functional as F

    k = int(round(period / YAW_WIDTH_DEG))
    n = len(frames)
    m = rng.integers(0, k, size=(copies, n))
    turns = rng.integers(0, int(round(360 / period)), size=(copies, n))
    crop, block = common.ROBOT_CROP, common.ROBOT_BLOCK
    feats, labels = [], []
    for c in range(copies):
        ang = sign * (m[c] * YAW_WIDTH_DEG + turns[c] * period)
        xs = common.preprocess_batch(rotate_frames(frames, ang, rng), crop, block)
        feats.append(features(model, xs))
        labels.append(m[c])
    f = np.concatenate([f for f, _ in feats])
    shapes = feats[0][1]
    y = np.concatenate(labels).astype(np.int64)
    for p in model.conv_parameters():
        p.requires_grad_(False)

    class Head(torch.nn.Module):
        """Hierarchy 2 on the stored maps (f16, flattened side by side)."""

        def __init__(self, net):
            super().__init__()
            self.net = net
            self.sizes = [int(np.prod(sh)) for sh in shapes]

        def forward(self, f):
            parts = torch.split(f.float(), self.sizes, dim=1)
            return self.net.hierarchy2([p.reshape(-1, *sh) for p, sh in zip(parts, shapes)])

    head = Head(model)
    params = [p for n_, p in model.named_parameters() if n_.startswith(("pool2", "yaw"))]
    t = common.fit(head, f, {"yaw": y}, lambda o, t, e: F.cross_entropy(o, t["yaw"]), epochs, lr, 128, seed,
                   params=params)
    return t, len(f)


def yaw_sign(train: common.Dataset, scene: str, data_dir: Path, zfocus: str) -> int:
    """Renders one yaw-30 frame of the first training image's pose and depth with the
    simulator and checks which software rotation sign reproduces it."""
    import subprocess

    i = 0
    out = data_dir / f"{scene}-yaw-check.png"
    lab = train.labels
    subprocess.run(
        [zfocus, "sim", "frame", "--scene", scene, "--defocus-um", repr(float(lab["defocus_um"][i])),
         "--pitch-deg", repr(float(lab["pitch_deg"][i])), "--roll-deg", repr(float(lab["roll_deg"][i])),
         "--yaw-deg", "30", "--seed", "5", "--out", str(out)],
        check=True, capture_output=True,
    )
    corr = check_rotation_sign(train.frames[i], common.read_gray_png(out), 30.0)
    print(f"rotation sign check (correlation with a rendered yaw-30 frame): {corr}")
    return 1 if corr[1] >= corr[-1] else -1


def evaluate(model, data: common.Dataset, tilts, period, yaw_mode, rng, sign):
    """Metrics per head on a test folder. yaw_mode: None (no yaw test), "rotated"
    (software rotations of the yaw-0 frames, the paper's self-generated test) or
    "rendered" (frames the simulator rendered at random yaw)."""
    crop, block = common.ROBOT_CROP, common.ROBOT_BLOCK
    lab = data.labels
    res = {}
    if yaw_mode != "rendered":
        x = common.preprocess_batch(data.frames, crop, block)
        p, r, d, _ = common.predict(model, x)
        tp = common.class_of(lab["pitch_deg"], tilts)
        tr = common.class_of(lab["roll_deg"], tilts)
        td = common.class_of(lab["defocus_um"], DEPTH_CENTRES_UM)
        res["pitch"] = common.metrics(tp, p.argmax(1), len(tilts))
        res["roll"] = common.metrics(tr, r.argmax(1), len(tilts))
        res["depth"] = common.metrics(td, d.argmax(1), len(DEPTH_CENTRES_UM))
        both = (tp == p.argmax(1)) & (tr == r.argmax(1))
        res["pose_accuracy"] = float(both.mean())
        res["n"] = int(len(x))
    k = int(round(period / YAW_WIDTH_DEG))
    if yaw_mode == "rotated":
        m = rng.integers(0, k, size=len(data))
        turns = rng.integers(0, int(round(360 / period)), size=len(data))
        ang = sign * (m * YAW_WIDTH_DEG + turns * period)
        x = common.preprocess_batch(rotate_frames(data.frames, ang, rng), crop, block)
        y = common.predict(model, x)[3]
        res["yaw"] = common.metrics(m, y.argmax(1), k, circular=True)
    elif yaw_mode == "rendered":
        x = common.preprocess_batch(data.frames, crop, block)
        y = common.predict(model, x)[3]
        truth = common.circular_class_of(lab["yaw_deg"], YAW_WIDTH_DEG, period)
        res["yaw"] = common.metrics(truth, y.argmax(1), k, circular=True)
        # The rendered yaws are continuous: how far the predicted centre is from the truth.
        err = np.mod(y.argmax(1) * YAW_WIDTH_DEG - lab["yaw_deg"] + period / 2, period) - period / 2
        res["yaw_abs_err_deg"] = {"mean": float(np.abs(err).mean()), "max": float(np.abs(err).max()),
                                  "within_2.5": float((np.abs(err) <= 2.5 + 1e-9).mean())}
    return res


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("robot", choices=["a", "b"])
    ap.add_argument("--train", required=True)
    ap.add_argument("--test", required=True, help="yaw-0 pose database test set")
    ap.add_argument("--test-uniform", help="extra: depths uniform within each 1 um class")
    ap.add_argument("--test-yaw", help="extra: frames rendered at random yaw")
    ap.add_argument("--base", help="robot B: robot A's torch weights (.pt)")
    ap.add_argument("--name", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--weights-dir", required=True, help="where the .pt weights go (outside the repository)")
    ap.add_argument("--zfocus", default="target/release/zfocus")
    ap.add_argument("--max-tilt-deg", type=float, default=20.0)
    ap.add_argument("--epochs", type=int, default=20)
    ap.add_argument("--yaw-epochs", type=int, default=30)
    ap.add_argument("--yaw-copies", type=int, default=12)
    ap.add_argument("--lr", type=float, default=3e-3)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--unfreeze", type=int, default=0, choices=[0, 1, 2],
                    help="robot B: fine-tune the last K residual blocks too (0: convolutions frozen)")
    ap.add_argument("--conv-lr-scale", type=float, default=0.1,
                    help="robot B: peak learning rate of the unfrozen blocks, relative to --lr")
    ap.add_argument("--augment-shift-px", type=int, default=0,
                    help="Hierarchy 1: shift each training frame by up to this many raw pixels (0: none)")
    ap.add_argument("--arch", default="full", choices=sorted(ARCHS),
                    help="network variant (robot B: must be the --base network's)")
    ap.add_argument("--unfreeze-stem", action="store_true",
                    help="robot B with --unfreeze 2: fine-tune the stem too (all convolutions)")
    ap.add_argument("--augment-rotate-deg", type=float, default=0.0,
                    help="Hierarchy 1: also turn each training frame by a random angle within +-this "
                         "(a planar rotation leaves pitch, roll and depth unchanged; 0: none)")
    ap.add_argument("--h2-from", help="torch weights (.pt) of a trained network of the same convolutions: keep "
                                      "its convolutions and Hierarchy 1, train Hierarchy 2 only")
    a = ap.parse_args()

    torch = common.torch_setup(a.seed)
    import torch.nn.functional as F

    scene = "robot-a" if a.robot == "a" else "robot-b"
    period = YAW_PERIOD_DEG[scene]
    tilts = tilt_centres(a.max_tilt_deg)
    n_yaw = int(round(period / YAW_WIDTH_DEG))
    out = Path(a.out)
    (out / "train-results").mkdir(parents=True, exist_ok=True)
    wdir = Path(a.weights_dir)
    wdir.mkdir(parents=True, exist_ok=True)
    crop, block = common.ROBOT_CROP, common.ROBOT_BLOCK
    rng = np.random.default_rng(a.seed)

    train = common.load_dataset(a.train)
    x = common.preprocess_batch(train.frames, crop, block)
    lab = train.labels
    targets = {
        "pitch": common.class_of(lab["pitch_deg"], tilts),
        "roll": common.class_of(lab["roll_deg"], tilts),
        "depth": common.class_of(lab["defocus_um"], DEPTH_CENTRES_UM),
    }
    print(f"train: {len(x)} images from {a.train}")
    model = make_net(len(tilts), len(DEPTH_CENTRES_UM), n_yaw, a.arch)

    def h1_loss(o, t, e):
        p, r, d, _ = o
        return F.cross_entropy(p, t["pitch"]) + F.cross_entropy(r, t["roll"]) + F.cross_entropy(d, t["depth"])

    class H1(torch.nn.Module):
        def __init__(self, net):
            super().__init__()
            self.net = net

        def forward(self, x):
            return (*self.net.hierarchy1(self.net.convs(x)), None)

    if a.h2_from:
        # Hierarchy 1 as trained before (same convolutions and heads); the yaw head anew.
        state = torch.load(a.h2_from)
        missing, unexpected = model.load_state_dict(
            {k: v for k, v in state.items() if not k.startswith(("pool2", "yaw"))}, strict=False)
        assert not unexpected and all(k.startswith(("pool2", "yaw")) for k in missing), (missing, unexpected)
        h1_params = []
    elif a.robot == "a":
        h1_params = h1_fit_params = None
        h1_model = H1(model)
    else:
        # Domain adaption: robot A's convolutions, frozen; pooling stage and heads
        # start from robot A's and are fine-tuned on B's (small) data.
        state = torch.load(a.base)
        # --unfreeze K: the last K residual blocks (convs2, then convs1), batch norms
        # included, are fine-tuned too, at --conv-lr-scale times the heads' peak rate.
        model.load_state_dict({k: v for k, v in state.items() if not k.startswith(("pool2", "yaw"))}, strict=False)
        for p in model.conv_parameters():
            p.requires_grad_(False)
        blocks = [model.convs1, model.convs2]
        tuned = blocks[len(blocks) - a.unfreeze:] if a.unfreeze else []
        if a.unfreeze_stem:  # every convolution fine-tuned (still started from robot A's)
            assert a.unfreeze == 2, "--unfreeze-stem needs --unfreeze 2"
            tuned = [model.stem] + tuned
        for m in tuned:
            for p in m.parameters():
                p.requires_grad_(True)
        head_params = [p for n_, p in model.named_parameters() if n_.startswith(("pool1", "pitch", "roll", "depth"))]
        conv_params = [p for m in tuned for p in m.parameters()]
        h1_params = head_params + conv_params
        groups = [{"params": head_params, "lr": a.lr}]
        if conv_params:
            groups.append({"params": conv_params, "lr": a.lr * a.conv_lr_scale})

        class H1Frozen(H1):
            def forward(self, x):
                n = self.net
                n.conv_eval()  # frozen: BN statistics stay robot A's
                for m in tuned:  # ... except in the blocks being fine-tuned
                    m.train(self.training)
                with torch.no_grad():
                    f0 = n.stem(x) if n.stem not in tuned else None
                    f1 = n.convs1(f0) if f0 is not None and n.convs1 not in tuned else None
                if f0 is None:
                    f0 = n.stem(x)
                if f1 is None:
                    f1 = n.convs1(f0)
                f2 = n.convs2(f1)
                return (*n.hierarchy1((f0, f1, f2)), None)

        h1_model = H1Frozen(model)
        h1_fit_params = groups
    h1_x, h1_aug = x, None
    if (a.augment_shift_px or a.augment_rotate_deg) and not a.h2_from:  # --h2-from: no Hierarchy 1 training
        # Augmentation: each raw frame moved by a random whole number of pixels (up to
        # --augment-shift-px each way, the robot off-centre in the crop), then preprocessed.
        s_px = a.augment_shift_px
        assert s_px <= (train.frames.shape[1] - crop[0]) // 2, "shift would bring wrapped pixels into the crop"

        def h1_aug(frames, gen):
            if a.augment_rotate_deg:
                ang = gen.uniform(-a.augment_rotate_deg, a.augment_rotate_deg, size=len(frames))
                frames = rotate_frames(frames, ang, gen)
            d = gen.integers(-s_px, s_px + 1, size=(len(frames), 2))
            moved = np.stack([np.roll(f, (int(dy), int(dx)), axis=(0, 1)) for f, (dy, dx) in zip(frames, d)])
            return common.preprocess_batch(moved, crop, block)

        h1_x = train.frames
    h1_s = 0.0
    if not a.h2_from:
        h1_s = common.fit(h1_model, h1_x, targets, h1_loss, a.epochs, a.lr, a.batch, a.seed, params=h1_fit_params,
                          augment=h1_aug)

    sign = yaw_sign(train, scene, wdir, a.zfocus)
    yaw_s, yaw_n = fit_yaw(model, train.frames, rng, period, sign, a.yaw_epochs, a.seed + 1, a.yaw_copies)

    results = {
        "name": a.name,
        "scene": scene,
        "params": common.param_count(model),
        "train_images": int(len(x)),
        "train_folder": str(a.train),
        "yaw_train_images": yaw_n,
        "epochs": a.epochs,
        "yaw_epochs": a.yaw_epochs,
        "lr": a.lr,
        "batch": a.batch,
        "torch_seed": a.seed,
        "arch": a.arch,
        "rotation_sign": sign,
        "h2_from": a.h2_from,
        "augment_rotate_deg": a.augment_rotate_deg,
        "h1_train_s": h1_s,
        "yaw_train_s": yaw_s,
        "tilt_centres_deg": tilts,
        "tests": {},
    }
    if a.robot == "b":
        results["base"] = str(a.base)
        results["trainable_params_h1"] = int(sum(p.numel() for p in h1_params))
        results["unfreeze_blocks"] = a.unfreeze
        results["unfreeze_stem"] = bool(a.unfreeze_stem)
        results["augment_shift_px"] = a.augment_shift_px
        results["conv_lr"] = a.lr * a.conv_lr_scale if a.unfreeze else None
    eval_rng = np.random.default_rng(10_000 + a.seed)
    test = common.load_dataset(a.test)
    results["tests"]["database"] = evaluate(model, test, tilts, period, "rotated", eval_rng, sign)
    results["tests"]["database"]["folder"] = str(a.test)
    if a.test_uniform:
        t = common.load_dataset(a.test_uniform)
        results["tests"]["uniform"] = evaluate(model, t, tilts, period, None, eval_rng, sign)
        results["tests"]["uniform"]["folder"] = str(a.test_uniform)
    if a.test_yaw:
        t = common.load_dataset(a.test_yaw)
        results["tests"]["rendered_yaw"] = evaluate(model, t, tilts, period, "rendered", eval_rng, sign)
        results["tests"]["rendered_yaw"]["folder"] = str(a.test_yaw)
    for k, v in results["tests"].items():
        s = {h: round(100 * v[h]["accuracy"], 2) for h in OUTPUTS if h in v}
        if "pose_accuracy" in v:
            s["pose"] = round(100 * v["pose_accuracy"], 2)
        print(f"test {k}: {s}")

    torch.save(model.state_dict(), wdir / f"{a.name}.pt")
    onnx_path = out / f"{a.name}.onnx"
    common.export_onnx(model, onnx_path, x[:2], OUTPUTS)
    results["onnx_max_abs_err"] = common.check_onnx(model, onnx_path, x[:64], OUTPUTS)
    results["onnx_bytes"] = onnx_path.stat().st_size
    results["timing"] = common.time_ort(onnx_path, train.frames[0], crop, block, repeats=1000)
    heads = [
        {"output": "pitch", "quantity": "pitch_deg", "centres": tilts, "width": 10.0, "circular": None},
        {"output": "roll", "quantity": "roll_deg", "centres": tilts, "width": 10.0, "circular": None},
        {"output": "depth", "quantity": "depth_um", "centres": DEPTH_CENTRES_UM, "width": 1.0, "circular": None},
        {"output": "yaw", "quantity": "yaw_deg", "centres": [YAW_WIDTH_DEG * i for i in range(n_yaw)],
         "width": YAW_WIDTH_DEG, "circular": period},
    ]
    common.write_metadata(out / f"{a.name}.json", a.name, scene, train.frames[0].shape, (50, 50), crop, block, heads)
    (out / "train-results" / f"{a.name}.json").write_text(json.dumps(results, indent=1) + "\n")
    print(json.dumps({k: v for k, v in results.items() if k != "tests"}, indent=1))


if __name__ == "__main__":
    main()
