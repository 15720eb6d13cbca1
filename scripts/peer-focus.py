#!/usr/bin/env python3
"""The eight spatial focus measures with OpenCV, timed, as a peer for zfocus's own.

Computes entropy, gray_variance, normalized_variance, laplacian_variance,
modified_laplacian, tenengrad, brenner and vollath_f4, as defined in
../shared/spec/focus-measures.md, with OpenCV's filters and sums on the frame
of host/benches/focus.rs, and prints them and the median time per frame.
OpenCV runs on one thread, like the Rust pass. The bench prints its own figures
(and the same checksum) beside its timings, so the two can be compared number
for number:

    CARGO_TARGET_DIR=target cargo bench -p zfocus --bench focus
    python3 scripts/peer-focus.py [RUNS]

The frame is not read from a file: it is made here again, the same way as the
bench's `frame_u8` (the 64-bit LCG of host/src/rng.rs, seed 42; the same f64
operations in the same order, truncated to u8), and its checksum
`sum((i + 1) * p_i)` is printed so that a mismatch shows.

On this frame all eight values are the same bits as the bench prints. OpenCV
gives the integer sums (each filter's CV_16S output is exact; cv2.sumElems and
cv2.norm add in f64 and can be off by a few 1e-7, see `exact`), and the last
step, one division of exact integers, is done as zfocus does it; entropy adds
its terms in order, as zfocus does, with numpy's log2 (libm's, which Rust
calls, could differ from it by an ulp on some other frame). What zfocus does
not do is take a variance from cv2.meanStdDev (`E[I^2] - E[I]^2` in f64, then
a square root): the script prints those too, for gray_variance the same bits
here, for laplacian_variance one ulp off.

Needs: pip install opencv-python-headless numpy. Nothing in CI runs this.
"""

import sys
import time

import cv2
import numpy as np

W = 256
H = 256
MASK = (1 << 64) - 1


def frame_u8():
    """host/benches/focus.rs `frame_u8`: a ramp, a darker disc and +-8 of noise."""
    state = 42
    px = np.empty(W * H, dtype=np.uint8)
    for i in range(W * H):
        state = (6364136223846793005 * state + 1442695040888963407) & MASK
        x, y = float(i % W), float(i // W)
        disc = -90.0 if (x - 128.0) ** 2 + (y - 120.0) ** 2 < 3600.0 else 0.0
        noise = float((state >> 32) >> 28) - 8.0
        v = 150.0 + 0.2 * x - 0.1 * y + disc + noise
        px[i] = int(min(max(v, 0.0), 255.0))
    return px.reshape(H, W)


def checksum(img):
    """sum((i + 1) * p_i) over the pixels in row order, as an integer."""
    flat = img.reshape(-1).astype(np.int64)
    return int(((np.arange(flat.size, dtype=np.int64) + 1) * flat).sum())


def exact(x):
    """An OpenCV sum or norm of integers as the exact integer it approximates.

    cv2.sumElems and cv2.norm add in f64 but not always exactly (NORM_L2SQR of
    this frame comes back as ...541.0000002); every sum here is an integer below
    2^53 and the error is far below 0.5, so rounding recovers it."""
    return int(round(x))


def variance(n, s, sq):
    """(n sum v^2 - (sum v)^2) / n^2 from exact integers, rounded once, as zfocus."""
    return float(n * sq - s * s) / (float(n) * float(n))


L2SQR, L1 = cv2.NORM_L2SQR, cv2.NORM_L1
# Second differences across and down (filter2D correlates; these are symmetric).
KX = np.array([[1.0, -2.0, 1.0]], dtype=np.float32)
KY = KX.T.copy()


def measures(img):
    """The eight spatial measures of an 8-bit frame, in the spec's order."""
    h, w = img.shape
    n, ni, nb = w * h, (w - 2) * (h - 2), (w - 2) * h

    # Summed in order, as zfocus does (np.sum would pair the terms up).
    hist = cv2.calcHist([img], [0], None, [256], [0, 256]).ravel()
    p = hist[hist > 0].astype(np.float64) / n
    entropy = float(-np.cumsum(p * np.log2(p))[-1])

    s = exact(cv2.sumElems(img)[0])
    gray_variance = variance(n, s, exact(cv2.norm(img, L2SQR)))
    normalized_variance = 0.0 if s == 0 else gray_variance / (s / n)

    # Each stencil runs over the whole frame (16-bit signed results, exact) and
    # is cropped to where it fits: no border value is ever used.
    lap = cv2.Laplacian(img, cv2.CV_16S, ksize=1)[1:-1, 1:-1]
    laplacian_variance = variance(ni, exact(cv2.sumElems(lap)[0]), exact(cv2.norm(lap, L2SQR)))

    hh = cv2.filter2D(img, cv2.CV_16S, KX)[1:-1, 1:-1]
    vv = cv2.filter2D(img, cv2.CV_16S, KY)[1:-1, 1:-1]
    modified_laplacian = (exact(cv2.norm(hh, L1)) + exact(cv2.norm(vv, L1))) / ni

    gx = cv2.Sobel(img, cv2.CV_16S, 1, 0, ksize=3)[1:-1, 1:-1]
    gy = cv2.Sobel(img, cv2.CV_16S, 0, 1, ksize=3)[1:-1, 1:-1]
    tenengrad = (exact(cv2.norm(gx, L2SQR)) + exact(cv2.norm(gy, L2SQR))) / ni

    brenner = exact(cv2.norm(img[:, 2:], img[:, :-2], L2SQR)) / nb

    a1 = exact(cv2.sumElems(cv2.multiply(img[:, :-1], img[:, 1:], dtype=cv2.CV_32S))[0])
    a2 = exact(cv2.sumElems(cv2.multiply(img[:, :-2], img[:, 2:], dtype=cv2.CV_32S))[0])
    vollath_f4 = (a1 - a2) / n

    return {
        "entropy": entropy,
        "gray_variance": gray_variance,
        "normalized_variance": normalized_variance,
        "laplacian_variance": laplacian_variance,
        "modified_laplacian": modified_laplacian,
        "tenengrad": tenengrad,
        "brenner": brenner,
        "vollath_f4": vollath_f4,
    }


def mean_std_variances(img):
    """gray_variance and laplacian_variance the usual OpenCV way (cv2.meanStdDev)."""
    f = img.astype(np.float32)
    _, sd = cv2.meanStdDev(f)
    lap = cv2.Laplacian(f, cv2.CV_32F, ksize=1)[1:-1, 1:-1]
    _, sd_lap = cv2.meanStdDev(lap)
    return float(sd[0, 0]) ** 2, float(sd_lap[0, 0]) ** 2


def main():
    runs = int(sys.argv[1]) if len(sys.argv) > 1 else 2000
    cv2.setNumThreads(1)
    img = frame_u8()
    print(f"frame {W} x {H}, checksum {checksum(img)}; OpenCV {cv2.__version__}, one thread")
    m = measures(img)
    for k, v in m.items():
        print(f"  {k:<20} {v!r}")
    gv, lv = mean_std_variances(img)
    for k, v in [("gray_variance", gv), ("laplacian_variance", lv)]:
        rel = abs(v - m[k]) / m[k]
        print(f"  {k:<20} {v!r} by cv2.meanStdDev (relative difference {rel:.1e})")

    times = []
    for _ in range(runs):
        t = time.perf_counter_ns()
        measures(img)
        times.append(time.perf_counter_ns() - t)
    times.sort()
    print(
        f"eight spatial measures, OpenCV: median {times[runs // 2] / 1e3:.1f} us, "
        f"best {times[0] / 1e3:.1f} us over {runs} runs"
    )


if __name__ == "__main__":
    main()
