//! Deterministic test images, generated bit for bit like
//! `host/tests/data/focus_reference.py` generates them, so that the reference
//! values that script printed (embedded in [`super::focus`]'s tests) are for the
//! same pixels.
//!
//! The generator is [`crate::rng::Lcg`] (Knuth's MMIX constants), as in the script.

use crate::rng::Lcg;

/// `random_u8(w, h, seed)`: every pixel `next_u32 >> 24`, row-major.
pub(crate) fn random_u8(w: usize, h: usize, seed: u64) -> Vec<u8> {
    let mut rng = Lcg::new(seed);
    (0..w * h).map(|_| (rng.next_u32() >> 24) as u8).collect()
}

/// `random_u16(w, h, seed)`: every pixel `next_u32 >> 16`, row-major.
pub(crate) fn random_u16(w: usize, h: usize, seed: u64) -> Vec<u16> {
    let mut rng = Lcg::new(seed);
    (0..w * h).map(|_| (rng.next_u32() >> 16) as u16).collect()
}

/// `gradient_u16(w, h, seed)`: `1000 + 1200 x + 900 y + (next_u32 >> 20)`, row-major
/// (at most 64 195 for 33 x 24).
pub(crate) fn gradient_u16(w: usize, h: usize, seed: u64) -> Vec<u16> {
    let mut rng = Lcg::new(seed);
    let mut px = Vec::with_capacity(w * h);
    for y in 0..h {
        for x in 0..w {
            let v = 1000 + 1200 * x as u32 + 900 * y as u32 + (rng.next_u32() >> 20);
            px.push(v.min(u32::from(u16::MAX)) as u16);
        }
    }
    px
}

/// `disc_u8(w, h, seed)`: a ramp with a bright disc and some noise,
/// `clip(floor(v + 0.5), 0, 255)` with
/// `v = 40 + 0.5 x + 0.8 y + (120 if dx*dx + dy*dy < r*r else 0) + 8 (next_f64 - 0.5)`,
/// `dx = x - w/2`, `dy = y - h/2`, `r = h/3` (the same operations in the same
/// order as the script, so the doubles are identical).
pub(crate) fn disc_u8(w: usize, h: usize, seed: u64) -> Vec<u8> {
    let mut rng = Lcg::new(seed);
    let (cx, cy, r) = (w as f64 / 2.0, h as f64 / 2.0, h as f64 / 3.0);
    let mut px = Vec::with_capacity(w * h);
    for y in 0..h {
        for x in 0..w {
            let (xf, yf) = (x as f64, y as f64);
            let (dx, dy) = (xf - cx, yf - cy);
            let inside = dx * dx + dy * dy < r * r;
            let disc = if inside { 120.0 } else { 0.0 };
            let v = 40.0 + 0.5 * xf + 0.8 * yf + disc + 8.0 * (rng.next_f64() - 0.5);
            px.push((v + 0.5).floor().clamp(0.0, 255.0) as u8);
        }
    }
    px
}
