#!/usr/bin/env python3
"""Reference values of the nine focus measures for zfocus's unit tests.

Computes every measure of ../shared/spec/focus-measures.md straight from its
definition with numpy float64 (no integer tricks, no shared code with the Rust
implementation) on a few deterministic test images, and prints them as Rust
constants; host/src/vision/focus.rs embeds the output.

The images come from the same 64-bit LCG as host/src/vision/test_images.rs
(Knuth's MMIX constants; each draw is the top 32 bits of the new state), so
they are bit-identical; a checksum per image, sum((i + 1) * p_i), lets the Rust
test prove it.

Run: python3 host/tests/data/focus_reference.py   (needs numpy)
"""

import math

import numpy as np

MASK = (1 << 64) - 1


class Lcg:
    def __init__(self, seed):
        self.state = seed & MASK

    def next_u32(self):
        self.state = (6364136223846793005 * self.state + 1442695040888963407) & MASK
        return self.state >> 32

    def next_f64(self):
        return self.next_u32() / 4294967296.0


def random_u8(w, h, seed):
    rng = Lcg(seed)
    return np.array([rng.next_u32() >> 24 for _ in range(w * h)], dtype=np.uint8).reshape(h, w)


def random_u16(w, h, seed):
    rng = Lcg(seed)
    return np.array([rng.next_u32() >> 16 for _ in range(w * h)], dtype=np.uint16).reshape(h, w)


def gradient_u16(w, h, seed):
    rng = Lcg(seed)
    px = []
    for y in range(h):
        for x in range(w):
            px.append(min(65535, 1000 + 1200 * x + 900 * y + (rng.next_u32() >> 20)))
    return np.array(px, dtype=np.uint16).reshape(h, w)


def disc_u8(w, h, seed):
    rng = Lcg(seed)
    cx, cy, r = w / 2.0, h / 2.0, h / 3.0
    px = []
    for y in range(h):
        for x in range(w):
            xf, yf = float(x), float(y)
            dx, dy = xf - cx, yf - cy
            inside = dx * dx + dy * dy < r * r
            disc = 120.0 if inside else 0.0
            v = 40.0 + 0.5 * xf + 0.8 * yf + disc + 8.0 * (rng.next_f64() - 0.5)
            px.append(min(255, max(0, math.floor(v + 0.5))))
    return np.array(px, dtype=np.uint8).reshape(h, w)


def constant_u8(w, h, value):
    return np.full((h, w), value, dtype=np.uint8)


def measures(img):
    """The nine measures of the spec, from the definitions."""
    I = img.astype(np.float64)
    H, W = I.shape
    N = I.size
    mu = I.mean()

    bins = img.astype(np.int64) if img.dtype == np.uint8 else img.astype(np.int64) >> 8
    counts = np.bincount(bins.ravel(), minlength=256)
    p = counts[counts > 0] / N
    entropy = float(-np.sum(p * np.log2(p)))

    gray_variance = float(np.mean((I - mu) ** 2))
    normalized_variance = gray_variance / mu if mu != 0 else 0.0

    c = I[1:-1, 1:-1]
    left, right = I[1:-1, :-2], I[1:-1, 2:]
    up, down = I[:-2, 1:-1], I[2:, 1:-1]
    L = left + right + up + down - 4.0 * c
    laplacian_variance = float(np.var(L))
    modified_laplacian = float(np.mean(np.abs(2 * c - left - right) + np.abs(2 * c - up - down)))

    ul, ur = I[:-2, :-2], I[:-2, 2:]
    dl, dr = I[2:, :-2], I[2:, 2:]
    gx = (ur - ul) + 2 * (right - left) + (dr - dl)
    gy = (dl + 2 * down + dr) - (ul + 2 * up + ur)
    tenengrad = float(np.mean(gx ** 2 + gy ** 2))

    brenner = float(np.mean((I[:, 2:] - I[:, :-2]) ** 2))
    vollath_f4 = float((np.sum(I[:, :-1] * I[:, 1:]) - np.sum(I[:, :-2] * I[:, 2:])) / N)

    F = np.fft.fft2(I - mu)
    fu = np.fft.fftfreq(W)
    fv = np.fft.fftfreq(H)
    r = np.sqrt(fu[None, :] ** 2 + fv[:, None] ** 2)
    P = np.abs(F) ** 2
    total = P.sum()
    spectral = float((r * P).sum() / total) if total != 0 else 0.0

    return [
        entropy,
        gray_variance,
        normalized_variance,
        laplacian_variance,
        modified_laplacian,
        tenengrad,
        brenner,
        vollath_f4,
        spectral,
    ]


def checksum(img):
    flat = [int(v) for v in img.ravel()]
    return sum((i + 1) * v for i, v in enumerate(flat))


IMAGES = [
    ("random_u8(17, 13, 1)", random_u8(17, 13, 1)),
    ("random_u8(1100, 4, 2)", random_u8(1100, 4, 2)),
    ("disc_u8(40, 31, 3)", disc_u8(40, 31, 3)),
    ("gradient_u16(33, 24, 4)", gradient_u16(33, 24, 4)),
    ("random_u16(23, 19, 5)", random_u16(23, 19, 5)),
    ("constant_u8(9, 7, 77)", constant_u8(9, 7, 77)),
    ("random_u8(3, 3, 6)", random_u8(3, 3, 6)),
]


def main():
    print("// Printed by host/tests/data/focus_reference.py (numpy %s)." % np.__version__)
    print("// (image, checksum sum((i + 1) * p_i), [entropy, gray_variance, normalized_variance,")
    print("//  laplacian_variance, modified_laplacian, tenengrad, brenner, vollath_f4, spectral])")
    print("const REFERENCE: [(&str, u128, [f64; 9]); %d] = [" % len(IMAGES))
    for name, img in IMAGES:
        values = ", ".join(repr(float(v)) for v in measures(img))
        print('    ("%s", %d, [%s]),' % (name, checksum(img), values))
    print("];")


if __name__ == "__main__":
    main()
