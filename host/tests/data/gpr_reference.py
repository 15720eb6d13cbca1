#!/usr/bin/env python3
"""Reference check of zfocus's Gaussian process regression against scikit-learn.

The data set (gpr_reference.csv, beside this script) is a synthetic focus sweep:
defocus z uniform in [-3, 3] um, and four focus-measure-like features of z, each
with 1 % Gaussian measurement noise:

    m1 = exp(-z^2 / 2)                              (Laplacian-variance-like peak)
    m2 = 1 / (1 + (z / 1.5)^2)                      (Tenengrad-like peak)
    m3 = 0.6 + 0.3 tanh(z / 1.2)                    (entropy-like, asymmetric)
    m4 = 0.5 + 0.2 z / 3 + 0.1 exp(-(z - 1)^2)      (modified-Laplacian-like)

200 training rows and 100 test rows (column `set`), from numpy's default_rng(2024).
The same function drives host/benches/gpr.rs.

The model on both sides: inputs min-max scaled to [0, 1] on the training rows,
targets standardised (training mean, population std), and
ConstantKernel(1.0) * RBF(length_scale=[1.0] * 4) + WhiteKernel(1.0) with
scikit-learn's default bounds (1e-5, 1e5) on every hyperparameter,
n_restarts_optimizer=5, normalize_y=False, random_state=0, and alpha=0 (instead
of the default 1e-10 jitter, so the two sides compute exactly the same
likelihood; the WhiteKernel keeps K positive definite).

Re-run (needs `pip install scikit-learn numpy`):

    python3 host/tests/data/gpr_reference.py generate   # rewrite the CSV (only if the
                                                        # data definition changes)
    python3 host/tests/data/gpr_reference.py fit        # fit scikit-learn, print the
                                                        # Rust constants

and paste the printed constants into host/src/depth/sklearn_check.rs, whose test
asserts that zfocus's fit is no worse: log marginal likelihood >= scikit-learn's
(minus 1e-6 relative) and test RMSE within 1 % of scikit-learn's.

    python3 host/tests/data/gpr_reference.py bench      # the n = 1000, d = 4 data of
                                                        # host/benches/gpr.rs (same
                                                        # SplitMix64 stream), fitted by
                                                        # scikit-learn: its LML and time,
                                                        # to set beside the bench's figures
"""

import csv
import sys
import time
from pathlib import Path

import numpy as np

CSV = Path(__file__).with_name("gpr_reference.csv")
N_TRAIN, N_TEST, SEED = 200, 100, 2024


def features(z, rng):
    f = np.stack(
        [
            np.exp(-z * z / 2.0),
            1.0 / (1.0 + (z / 1.5) ** 2),
            0.6 + 0.3 * np.tanh(z / 1.2),
            0.5 + 0.2 * z / 3.0 + 0.1 * np.exp(-((z - 1.0) ** 2)),
        ],
        axis=1,
    )
    return f + 0.01 * rng.standard_normal(f.shape)


def generate():
    rng = np.random.default_rng(SEED)
    n = N_TRAIN + N_TEST
    z = rng.uniform(-3.0, 3.0, n)
    x = features(z, rng)
    with CSV.open("w", newline="") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(["set", "z_um", "m1", "m2", "m3", "m4"])
        for i in range(n):
            w.writerow(
                ["train" if i < N_TRAIN else "test", repr(float(z[i]))]
                + [repr(float(v)) for v in x[i]]
            )
    print(f"wrote {CSV}")


def load():
    rows = list(csv.DictReader(CSV.open()))
    sets = {}
    for s in ("train", "test"):
        r = [row for row in rows if row["set"] == s]
        x = np.array([[float(row[f"m{k}"]) for k in range(1, 5)] for row in r])
        z = np.array([float(row["z_um"]) for row in r])
        sets[s] = (x, z)
    return sets


def fit():
    from sklearn.gaussian_process import GaussianProcessRegressor
    from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel

    sets = load()
    x, z = sets["train"]
    xt, zt = sets["test"]
    lo, hi = x.min(axis=0), x.max(axis=0)
    xs, xts = (x - lo) / (hi - lo), (xt - lo) / (hi - lo)
    mean, std = z.mean(), z.std()
    ys = (z - mean) / std

    kernel = ConstantKernel(1.0) * RBF(length_scale=[1.0] * 4) + WhiteKernel(1.0)
    gpr = GaussianProcessRegressor(
        kernel=kernel, alpha=0.0, n_restarts_optimizer=5, normalize_y=False, random_state=0
    )
    t = time.perf_counter()
    gpr.fit(xs, ys)
    seconds = time.perf_counter() - t
    pred = gpr.predict(xts) * std + mean
    rmse = float(np.sqrt(np.mean((pred - zt) ** 2)))
    p = gpr.kernel_.get_params()
    c = p["k1__k1__constant_value"]
    ls = p["k1__k2__length_scale"]
    noise = p["k2__noise_level"]
    lml = float(gpr.log_marginal_likelihood_value_)
    c, noise = float(c), float(noise)
    import sklearn

    print(f"# scikit-learn {sklearn.__version__}, numpy {np.__version__}, fit {seconds:.2f} s")
    print(f"# kernel: {gpr.kernel_}")
    print(f"const SKLEARN_LML: f64 = {lml!r};")
    print(f"const SKLEARN_CONSTANT: f64 = {c!r};")
    print(f"const SKLEARN_LENGTH_SCALES: [f64; 4] = [{', '.join(repr(float(v)) for v in ls)}];")
    print(f"const SKLEARN_NOISE_LEVEL: f64 = {noise!r};")
    print(f"const SKLEARN_TEST_RMSE_UM: f64 = {rmse!r};")


def splitmix_uniforms(seed):
    """The SplitMix64 stream of host/benches/gpr.rs, as floats in [0, 1)."""
    mask = (1 << 64) - 1
    state = seed
    while True:
        state = (state + 0x9E3779B97F4A7C15) & mask
        z = state
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & mask
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & mask
        yield ((z ^ (z >> 31)) >> 11) / float(1 << 53)


def bench_data(n=1000, seed=1):
    """host/benches/gpr.rs's `sweep(n, seed)`, draw for draw."""
    import math

    u = splitmix_uniforms(seed)

    def normal():
        u1, u2 = max(next(u), 1e-300), next(u)
        return math.sqrt(-2.0 * math.log(u1)) * math.cos(2.0 * math.pi * u2)

    z = [-3.0 + 6.0 * next(u) for _ in range(n)]
    x = []
    for zi in z:
        f = [
            math.exp(-zi * zi / 2.0),
            1.0 / (1.0 + (zi / 1.5) * (zi / 1.5)),
            0.6 + 0.3 * math.tanh(zi / 1.2),
            0.5 + 0.2 * zi / 3.0 + 0.1 * math.exp(-((zi - 1.0) * (zi - 1.0))),
        ]
        x.append([v + 0.01 * normal() for v in f])
    return np.array(x), np.array(z)


def bench():
    from sklearn.gaussian_process import GaussianProcessRegressor
    from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel

    x, z = bench_data()
    lo, hi = x.min(axis=0), x.max(axis=0)
    xs = (x - lo) / (hi - lo)
    ys = (z - z.mean()) / z.std()
    kernel = ConstantKernel(1.0) * RBF(length_scale=[1.0] * 4) + WhiteKernel(1.0)
    gpr = GaussianProcessRegressor(
        kernel=kernel, alpha=0.0, n_restarts_optimizer=5, normalize_y=False, random_state=0
    )
    t = time.perf_counter()
    gpr.fit(xs, ys)
    print(f"scikit-learn n=1000 d=4: fit {time.perf_counter() - t:.1f} s, "
          f"log marginal likelihood {gpr.log_marginal_likelihood_value_:.6f}, kernel {gpr.kernel_}")


if __name__ == "__main__":
    {"generate": generate, "fit": fit, "bench": bench}[sys.argv[1] if len(sys.argv) > 1 else "fit"]()
