//! Vector kernels of the GP's inner loops: a vectorisable `exp`, sums and dot
//! products with independent accumulators, and the forward substitution of
//! a prediction's sigma.
//!
//! They are written as plain loops that the compiler vectorises; callers run
//! them inside `pulp::Arch::dispatch` with `#[inline(always)]` closures, so
//! the same code is compiled for AVX2 and chosen at run time, while the
//! binary still runs on any x86-64. No fused multiply-add is used, so every
//! path rounds the same way and a model predicts bit for bit the same on
//! every machine. This module owns arithmetic on slices only.

/// `exp(x)` for `x <= 0`, within 2 ulp of `f64::exp`, as branch-free
/// arithmetic that vectorises (the library `exp` is a scalar call).
///
/// Below `-708` the result is `exp(-708) ~ 3.3e-308` instead of a smaller
/// subnormal or zero: in a covariance that is as good as zero. NaN maps to
/// `exp(-708)` too; callers never pass one.
#[inline(always)]
pub(crate) fn exp_nonpositive(x: f64) -> f64 {
    // 1.5 * 2^52: adding it rounds to an integer held in the low mantissa bits.
    const SHIFT: f64 = 6_755_399_441_055_744.0;
    // ln 2 split so that k * LN2_HI is exact for |k| < 2^21 (fdlibm's split).
    const LN2_HI: f64 = 6.931_471_803_691_238_164_90e-1;
    const LN2_LO: f64 = 1.908_214_929_270_587_700_02e-10;
    // Taylor coefficients 1/13! .. 1/2!; |r| <= ln(2)/2 makes the truncation
    // error below 1e-17.
    const C: [f64; 12] = [
        1.0 / 6_227_020_800.0,
        1.0 / 479_001_600.0,
        1.0 / 39_916_800.0,
        1.0 / 3_628_800.0,
        1.0 / 362_880.0,
        1.0 / 40_320.0,
        1.0 / 5_040.0,
        1.0 / 720.0,
        1.0 / 120.0,
        1.0 / 24.0,
        1.0 / 6.0,
        0.5,
    ];
    #[allow(clippy::neg_cmp_op_on_partial_ord)] // NaN must take the clamp too
    let x = if !(x >= -708.0) { -708.0 } else { x };
    let t = x * std::f64::consts::LOG2_E + SHIFT;
    let k = t - SHIFT;
    let r = (x - k * LN2_HI) - k * LN2_LO;
    let mut p = C[0];
    for c in &C[1..] {
        p = p * r + c;
    }
    p = p * r + 1.0;
    p = p * r + 1.0;
    // 2^k from the integer in t's low bits: k + 1023 in the exponent field.
    let bits = t
        .to_bits()
        .wrapping_sub(SHIFT.to_bits())
        .wrapping_add(1023)
        << 52;
    p * f64::from_bits(bits)
}

/// Number of independent accumulators in the reductions: four AVX2 vectors.
const LANES: usize = 16;

/// Reduces the accumulators in a fixed tree.
#[inline(always)]
fn reduce(acc: &[f64; LANES]) -> f64 {
    let mut s = [0.0; 4];
    for (i, v) in acc.iter().enumerate() {
        s[i % 4] += v;
    }
    (s[0] + s[1]) + (s[2] + s[3])
}

/// `sum_i v_i`.
#[inline(always)]
pub(crate) fn sum(v: &[f64]) -> f64 {
    let mut acc = [0.0; LANES];
    let chunks = v.chunks_exact(LANES);
    let rest = chunks.remainder();
    for c in chunks {
        for (a, x) in acc.iter_mut().zip(c) {
            *a += x;
        }
    }
    reduce(&acc) + rest.iter().sum::<f64>()
}

/// `sum_i a_i b_i` over the length of `a` (`b` at least as long).
#[inline(always)]
pub(crate) fn dot(a: &[f64], b: &[f64]) -> f64 {
    let b = &b[..a.len()];
    let mut acc = [0.0; LANES];
    let ac = a.chunks_exact(LANES);
    let bc = b.chunks_exact(LANES);
    let (ar, br) = (ac.remainder(), bc.remainder());
    for (x, y) in ac.zip(bc) {
        for ((s, xi), yi) in acc.iter_mut().zip(x).zip(y) {
            *s += xi * yi;
        }
    }
    let mut tail = 0.0;
    for (x, y) in ar.iter().zip(br) {
        tail += x * y;
    }
    reduce(&acc) + tail
}

/// `sum_i w_i (z_i - z0)^2` over the length of `w`.
#[inline(always)]
pub(crate) fn weighted_sq_dist(w: &[f64], z: &[f64], z0: f64) -> f64 {
    let z = &z[..w.len()];
    let mut acc = [0.0; LANES];
    let wc = w.chunks_exact(LANES);
    let zc = z.chunks_exact(LANES);
    let (wr, zr) = (wc.remainder(), zc.remainder());
    for (wc, zc) in wc.zip(zc) {
        for ((a, wi), zi) in acc.iter_mut().zip(wc).zip(zc) {
            let dz = zi - z0;
            *a += wi * (dz * dz);
        }
    }
    let mut tail = 0.0;
    for (wi, zi) in wr.iter().zip(zr) {
        let dz = zi - z0;
        tail += wi * (dz * dz);
    }
    reduce(&acc) + tail
}

/// Solves `L v = b` in place by forward substitution, `L` lower triangular
/// with its rows packed (row `i` is `L[i, 0..=i]`, starting at `i (i+1)/2`).
#[inline(always)]
pub(crate) fn forward_rows(l_rows: &[f64], b: &mut [f64]) {
    let mut start = 0;
    for i in 0..b.len() {
        let row = &l_rows[start..start + i + 1];
        let (done, rest) = b.split_at_mut(i);
        let s = dot(&row[..i], done);
        rest[0] = (rest[0] - s) / row[i];
        start += i + 1;
    }
}

/// Runs `f` compiled for the best instruction set this CPU has.
macro_rules! dispatch {
    ($body:expr) => {
        pulp::Arch::new().dispatch(
            #[inline(always)]
            || $body,
        )
    };
}
pub(crate) use dispatch;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_matches_the_library_to_two_ulp() {
        let mut worst = 0.0f64;
        let mut x = 0.0;
        while x > -708.0 {
            let (a, b) = (exp_nonpositive(x), x.exp());
            worst = worst.max(((a - b) / b).abs());
            x -= 0.000_731;
        }
        assert!(worst <= 2.0 * f64::EPSILON, "worst relative error {worst:e}");
        assert_eq!(exp_nonpositive(0.0), 1.0);
        assert!(exp_nonpositive(-1e300) < 1e-307);
        assert!(exp_nonpositive(f64::NEG_INFINITY) < 1e-307);
        assert!(exp_nonpositive(f64::NAN) < 1e-307);
        let v: Vec<f64> = (0..100).map(|i| -(i as f64) * 0.37).collect();
        let vec_exp: Vec<f64> = dispatch!(v.iter().map(|&x| exp_nonpositive(x)).collect());
        for (x, e) in v.iter().zip(&vec_exp) {
            assert_eq!(*e, exp_nonpositive(*x));
        }
    }

    #[test]
    fn reductions_match_naive_sums() {
        let a: Vec<f64> = (0..37).map(|i| (i as f64 * 0.7).sin()).collect();
        let b: Vec<f64> = (0..40).map(|i| (i as f64 * 0.3).cos()).collect();
        let naive: f64 = a.iter().zip(&b).map(|(x, y)| x * y).sum();
        assert!((dispatch!(dot(&a, &b)) - naive).abs() < 1e-13);
        assert!((dispatch!(sum(&a)) - a.iter().sum::<f64>()).abs() < 1e-13);
        let wsd: f64 = a.iter().zip(&b).map(|(w, z)| w * (z - 0.2) * (z - 0.2)).sum();
        assert!((dispatch!(weighted_sq_dist(&a, &b, 0.2)) - wsd).abs() < 1e-13);
    }

    #[test]
    fn forward_substitution_solves() {
        // L = [[2, 0, 0], [1, 3, 0], [-1, 2, 4]], b = L * [1, -1, 0.5].
        let l_rows = [2.0, 1.0, 3.0, -1.0, 2.0, 4.0];
        let mut b = [2.0, -2.0, -1.0];
        dispatch!(forward_rows(&l_rows, &mut b));
        assert_eq!(b, [1.0, -1.0, 0.5]);
    }
}
