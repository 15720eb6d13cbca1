#!/usr/bin/env python3
"""The raw GPR error of a tracking family, and what a filter can make of it.

Reads the traces `zfocus track --sim --family --out DIR` writes (one CSV per trajectory)
and prints, per trajectory: the raw RMSE, the fused / raw ratio the controller reached,
how heavy the error's tail is (median and 99th percentile |error|, the share of the
squared error carried by the frames beyond 15 nm), and how well the sigma sent with each
measurement follows the error (RMS of error / sigma, and the correlation of |error| with
sigma). Then, over all trajectories, the error by true depth in 0.2 um bands beside the
mean sigma sent there.

A Kalman filter weighs each measurement by the variance sent with it; where the error
is heavy-tailed and banded by depth while the sigma is flat, no filter tuning can weigh
the bad frames down, and the fused / raw ratio is bounded by the estimator, not the
filter (issue 16's notes).

Usage: python3 scripts/family-errors.py DIR   (numpy needed: pip install numpy)
"""

import csv
import pathlib
import sys

import numpy as np


def load(path):
    cols = {"truth_um": [], "raw_um": [], "raw_sigma_um": [], "fused_um": []}
    with open(path, newline="") as f:
        for row in csv.DictReader(f):
            for k in cols:
                v = row.get(k, "")
                cols[k].append(float(v) if v not in ("", "NaN", "nan") else np.nan)
    return {k: np.array(v) for k, v in cols.items()}


def main():
    if len(sys.argv) != 2:
        sys.exit(__doc__.split("\n\n")[-1])
    folder = pathlib.Path(sys.argv[1])
    files = sorted(folder.glob("*.csv"))
    if not files:
        sys.exit(f"{folder}: no trace CSV files (write them with track --family --out {folder})")
    print(f"{'trajectory':28} {'raw nm':>7} {'fused/raw':>9} {'|e| p50':>8} {'p99':>6} "
          f"{'>15 nm':>7} {'of MSE':>7} {'rms e/s':>8} {'corr':>5}")
    depth, err, sig = [], [], []
    for p in files:
        d = load(p)
        ok = np.isfinite(d["raw_um"]) & np.isfinite(d["truth_um"])
        if not ok.any():
            print(f"{p.stem:28} no finite rows")
            continue
        e = (d["raw_um"][ok] - d["truth_um"][ok]) * 1000.0
        s = d["raw_sigma_um"][ok] * 1000.0
        fused = d["fused_um"][ok]
        fo = np.isfinite(fused)
        ratio = (np.sqrt(np.mean(((fused[fo] - d["truth_um"][ok][fo]) * 1000.0) ** 2))
                 / np.sqrt(np.mean(e[fo] ** 2))) if fo.any() else np.nan
        a = np.abs(e)
        big = a > 15.0
        share = np.sum(e[big] ** 2) / np.sum(e ** 2) if np.sum(e ** 2) > 0 else np.nan
        corr = np.corrcoef(a, s)[0, 1] if np.std(s) > 0 and np.std(a) > 0 else np.nan
        print(f"{p.stem:28} {np.sqrt(np.mean(e ** 2)):7.1f} {ratio:9.2f} {np.median(a):8.1f} "
              f"{np.percentile(a, 99):6.1f} {big.mean():7.3f} {share:7.2f} "
              f"{np.sqrt(np.mean((e / s) ** 2)):8.2f} {corr:5.2f}")
        if not p.stem.startswith("steps"):
            depth.append(d["truth_um"][ok])
            err.append(e)
            sig.append(s)
    if not depth:
        return
    depth, err, sig = np.concatenate(depth), np.concatenate(err), np.concatenate(sig)
    print("\nby true depth (all but the steps): band, frames, RMS error nm, sd nm, mean sigma sent nm")
    edges = np.arange(-2.6, 2.61, 0.2)
    for lo, hi in zip(edges[:-1], edges[1:]):
        m = (depth >= lo) & (depth < hi)
        if m.sum() < 20:
            continue
        print(f"  {lo:+.1f} .. {hi:+.1f} um {m.sum():6d} {np.sqrt(np.mean(err[m] ** 2)):7.1f} "
              f"{np.std(err[m]):7.1f} {np.mean(sig[m]):7.1f}")


if __name__ == "__main__":
    main()
