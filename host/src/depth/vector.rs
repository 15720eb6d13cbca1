//! Vector kernels of the GP's inner loops: a vectorisable `exp`, sums and dot
//! products with independent accumulators, and the forward substitution of
//! a prediction's sigma.
//!
//! They are written as plain `#[inline(always)]` loops that the compiler
//! vectorises; callers wrap them in [`simd_fn!`] functions, so the same code
//! is compiled for AVX2 and chosen at run time, while the binary still runs
//! on any x86-64. No fused multiply-add is used, so every
//! path rounds the same way and a model predicts bit for bit the same on
//! every machine. This module owns arithmetic on slices only.

// Indexed loops over fixed-size arrays are the form that vectorises here.
#![allow(clippy::needless_range_loop)]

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
    const LN2_HI: f64 = f64::from_bits(0x3fe6_2e42_fee0_0000);
    const LN2_LO: f64 = f64::from_bits(0x3dea_39ef_3579_3c76);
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
    let bits = t.to_bits().wrapping_sub(SHIFT.to_bits()).wrapping_add(1023) << 52;
    p * f64::from_bits(bits)
}

/// Number of independent accumulators in the reductions: four AVX2 vectors.
const LANES: usize = 16;

/// Reduces the accumulators in a fixed tree: the four vectors added lane by
/// lane, then the halves of the sum, then its two lanes (the order of an
/// AVX2 horizontal sum; pairing neighbouring lanes first instead makes the
/// compiler shuffle the accumulators inside the hot loop).
#[inline(always)]
fn reduce(acc: &[f64; LANES]) -> f64 {
    let mut s = [0.0; 4];
    for c in acc.chunks_exact(4) {
        for (a, v) in s.iter_mut().zip(c) {
            *a += v;
        }
    }
    (s[0] + s[2]) + (s[1] + s[3])
}

/// The chunk as a fixed-size array: with the length in the type the
/// compiler keeps the sixteen accumulators in four vector registers (with a
/// slice it interleaves them through shuffles). `chunks_exact` guarantees
/// the length, so the fallback is never taken.
#[inline(always)]
fn block(c: &[f64]) -> &[f64; LANES] {
    const ZERO: [f64; LANES] = [0.0; LANES];
    c.try_into().unwrap_or(&ZERO)
}

/// `sum_i v_i`.
#[inline(always)]
pub(crate) fn sum(v: &[f64]) -> f64 {
    let mut acc = [0.0; LANES];
    let chunks = v.chunks_exact(LANES);
    let rest = chunks.remainder();
    for c in chunks {
        let c = block(c);
        for i in 0..LANES {
            acc[i] += c[i];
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
        let (x, y) = (block(x), block(y));
        for i in 0..LANES {
            acc[i] += x[i] * y[i];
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
        let (wc, zc) = (block(wc), block(zc));
        for i in 0..LANES {
            let dz = zc[i] - z0;
            acc[i] += wc[i] * (dz * dz);
        }
    }
    let mut tail = 0.0;
    for (wi, zi) in wr.iter().zip(zr) {
        let dz = zi - z0;
        tail += wi * (dz * dz);
    }
    reduce(&acc) + tail
}

/// `sum_i a_i b_i (z_i - z0)` over the length of `a` (`b` and `z` at least as long).
#[inline(always)]
pub(crate) fn weighted_offset_sum(a: &[f64], b: &[f64], z: &[f64], z0: f64) -> f64 {
    let (b, z) = (&b[..a.len()], &z[..a.len()]);
    let mut acc = [0.0; LANES];
    let ac = a.chunks_exact(LANES);
    let bc = b.chunks_exact(LANES);
    let zc = z.chunks_exact(LANES);
    let (ar, br, zr) = (ac.remainder(), bc.remainder(), zc.remainder());
    for ((ac, bc), zc) in ac.zip(bc).zip(zc) {
        let (ac, bc, zc) = (block(ac), block(bc), block(zc));
        for i in 0..LANES {
            acc[i] += (ac[i] * bc[i]) * (zc[i] - z0);
        }
    }
    let mut tail = 0.0;
    for ((ai, bi), zi) in ar.iter().zip(br).zip(zr) {
        tail += (ai * bi) * (zi - z0);
    }
    reduce(&acc) + tail
}

/// `x` rounded up to a multiple of [`LANES`].
pub(crate) const fn round_up(x: usize) -> usize {
    x.div_ceil(LANES) * LANES
}

/// A lower-triangular factor `L` stored for forward substitution: row `i`'s
/// off-diagonal part `L[i, 0..i]` contiguous and padded with zeros to a
/// multiple of [`LANES`] (so every dot product runs in whole blocks, with no
/// scalar tail), and the reciprocal diagonal apart.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct LowerRows {
    n: usize,
    data: Vec<f64>,
    inv_diag: Vec<f64>,
}

impl LowerRows {
    /// From the lower triangle of a column-major `n x n` matrix.
    pub(crate) fn from_col_major(l: &[f64], n: usize) -> Self {
        let mut data = Vec::with_capacity(n * n / 2 + n * LANES / 2 + LANES);
        for i in 0..n {
            data.extend((0..i).map(|j| l[j * n + i]));
            data.resize(data.len() + round_up(i) - i, 0.0);
        }
        let inv_diag = (0..n).map(|i| 1.0 / l[i * n + i]).collect();
        Self { n, data, inv_diag }
    }

    /// Length of a right-hand side: `n` rounded up to whole blocks.
    pub(crate) fn padded_len(&self) -> usize {
        round_up(self.n)
    }

    /// Solves `L v = b` in place; `b` has [`padded_len`](Self::padded_len)
    /// entries, those past `n` finite (they meet only zeros of `L`).
    #[inline(always)]
    pub(crate) fn forward(&self, b: &mut [f64]) {
        let mut start = 0;
        for i in 0..self.n {
            let len = round_up(i);
            let s = dot_blocks(&self.data[start..start + len], &b[..len]);
            b[i] = (b[i] - s) * self.inv_diag[i];
            start += len;
        }
    }

    /// Solves `L V = B` for `P` right-hand sides stored interleaved
    /// (`panel[i * P + b]`, `n * P` entries): each entry of `L` is loaded
    /// once for all of them.
    #[inline(always)]
    pub(crate) fn forward_panel<const P: usize>(&self, panel: &mut [f64]) {
        let mut start = 0;
        for i in 0..self.n {
            let row = &self.data[start..start + i];
            let (done, rest) = panel.split_at_mut(i * P);
            // Two sets of accumulators (even and odd j) for instruction-level
            // parallelism.
            let mut acc = [[0.0f64; P]; 2];
            let pairs = row.chunks_exact(2);
            let tail = pairs.remainder();
            for (lj, vj) in pairs.zip(done.chunks_exact(2 * P)) {
                for (h, a) in acc.iter_mut().enumerate() {
                    let l = lj[h];
                    for (s, v) in a.iter_mut().zip(&vj[h * P..(h + 1) * P]) {
                        *s += l * v;
                    }
                }
            }
            if let Some(&l) = tail.first() {
                let vj = &done[(i - 1) * P..i * P];
                for (s, v) in acc[0].iter_mut().zip(vj) {
                    *s += l * v;
                }
            }
            let inv = self.inv_diag[i];
            for (b, v) in rest[..P].iter_mut().enumerate() {
                *v = (*v - (acc[0][b] + acc[1][b])) * inv;
            }
            start += round_up(i);
        }
    }
}

/// [`dot`] for lengths that are whole blocks (no tail).
#[inline(always)]
fn dot_blocks(a: &[f64], b: &[f64]) -> f64 {
    let mut acc = [0.0; LANES];
    for (x, y) in a.chunks_exact(LANES).zip(b.chunks_exact(LANES)) {
        let (x, y) = (block(x), block(y));
        for i in 0..LANES {
            acc[i] += x[i] * y[i];
        }
    }
    reduce(&acc)
}

/// Defines a function whose body is compiled twice, for AVX2 + FMA
/// (x86-64-v3) and for baseline x86-64, and runs the best one this CPU
/// has (pulp's run-time dispatch; no `unsafe` here):
///
/// `simd_fn! { pub(crate) fn name<'a>(x: &'a [f64], y: f64) -> f64 { .. } }`
///
/// The body should call only `#[inline(always)]` helpers (those of this
/// module) so they are compiled with the same features. A closure would not
/// do: its `FnOnce` shim is not inlined into the dispatched code.
macro_rules! simd_fn {
    (
        $(#[$attr:meta])*
        $vis:vis fn $name:ident<$lt:lifetime>($($arg:ident: $ty:ty),* $(,)?) -> $ret:ty $body:block
    ) => {
        $(#[$attr])*
        #[allow(clippy::needless_lifetimes)]
        $vis fn $name<$lt>($($arg: $ty),*) -> $ret {
            struct Op<$lt> {
                $($arg: $ty,)*
            }
            impl<$lt> pulp::WithSimd for Op<$lt> {
                type Output = $ret;
                #[inline(always)]
                fn with_simd<S: pulp::Simd>(self, _simd: S) -> $ret {
                    let Op { $($arg,)* } = self;
                    $body
                }
            }
            pulp::Arch::new().dispatch(Op { $($arg,)* })
        }
    };
}
pub(crate) use simd_fn;

simd_fn! {
    /// Projections `p_i = u_i . k` of `k` on the rows `u_i` of `u` (`lam.len()` rows of
    /// `k.len()` values): returns `(sum p_i^2 / lam_i, sum p_i^2)`.
    pub(crate) fn project_rows<'a>(u: &'a [f64], lam: &'a [f64], k: &'a [f64]) -> (f64, f64) {
        let mut explained = 0.0;
        let mut captured = 0.0;
        for (row, &l) in u.chunks_exact(k.len()).zip(lam) {
            let p = dot(row, k);
            explained += p * p / l;
            captured += p * p;
        }
        (explained, captured)
    }
}

simd_fn! {
    /// [`dot`], dispatched.
    pub(crate) fn dot_simd<'a>(a: &'a [f64], b: &'a [f64]) -> f64 {
        dot(a, b)
    }
}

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
        assert!(
            worst <= 2.0 * f64::EPSILON,
            "worst relative error {worst:e}"
        );
        assert_eq!(exp_nonpositive(0.0), 1.0);
        assert!(exp_nonpositive(-1e300) < 1e-307);
        assert!(exp_nonpositive(f64::NEG_INFINITY) < 1e-307);
        assert!(exp_nonpositive(f64::NAN) < 1e-307);
        let v: Vec<f64> = (0..100).map(|i| -(i as f64) * 0.37).collect();
        simd_fn! {
            fn exp_all<'a>(v: &'a [f64], out: &'a mut [f64]) -> () {
                for (o, &x) in out.iter_mut().zip(v) {
                    *o = exp_nonpositive(x);
                }
            }
        }
        let mut vec_exp = vec![0.0; v.len()];
        exp_all(&v, &mut vec_exp);
        for (x, e) in v.iter().zip(&vec_exp) {
            assert_eq!(*e, exp_nonpositive(*x));
        }
    }

    #[test]
    fn reductions_match_naive_sums() {
        let a: Vec<f64> = (0..37).map(|i| (i as f64 * 0.7).sin()).collect();
        let b: Vec<f64> = (0..40).map(|i| (i as f64 * 0.3).cos()).collect();
        let naive: f64 = a.iter().zip(&b).map(|(x, y)| x * y).sum();
        assert!((dot_simd(&a, &b) - naive).abs() < 1e-13);
        assert_eq!(dot_simd(&a, &b), dot(&a, &b));
        assert!((sum(&a) - a.iter().sum::<f64>()).abs() < 1e-13);
        let wsd: f64 = a
            .iter()
            .zip(&b)
            .map(|(w, z)| w * (z - 0.2) * (z - 0.2))
            .sum();
        assert!((weighted_sq_dist(&a, &b, 0.2) - wsd).abs() < 1e-13);
        let c: Vec<f64> = (0..45).map(|i| (i as f64 * 0.11).exp()).collect();
        let wos: f64 = a
            .iter()
            .zip(&b)
            .zip(&c)
            .map(|((a, b), z)| a * b * (z - 0.4))
            .sum();
        assert!((weighted_offset_sum(&a, &b, &c, 0.4) - wos).abs() < 1e-12);
    }

    #[test]
    fn forward_substitution_solves() {
        // A 40 x 40 lower factor (column-major), and b = L x for a known x:
        // long enough for whole blocks and padding.
        let n = 40;
        let mut l = vec![f64::NAN; n * n];
        for j in 0..n {
            for i in j..n {
                l[j * n + i] = if i == j {
                    2.0
                } else {
                    ((i * 7 + j * 3) % 5) as f64 * 0.1 - 0.2
                };
            }
        }
        let x: Vec<f64> = (0..n).map(|i| (i as f64 * 0.37).sin()).collect();
        let b: Vec<f64> = (0..n)
            .map(|i| (0..=i).map(|j| l[j * n + i] * x[j]).sum())
            .collect();
        let rows = LowerRows::from_col_major(&l, n);
        assert_eq!(rows.padded_len(), 48);
        let mut v = b.clone();
        v.resize(48, 0.0);
        rows.forward(&mut v);
        for (a, e) in v.iter().zip(&x) {
            assert!((a - e).abs() < 1e-12, "{a} vs {e}");
        }
        // The same for three interleaved right-hand sides.
        let mut panel: Vec<f64> = b.iter().flat_map(|&v| [v, 2.0 * v, -v]).collect();
        rows.forward_panel::<3>(&mut panel);
        for (i, e) in x.iter().enumerate() {
            assert!((panel[3 * i] - e).abs() < 1e-12);
            assert!((panel[3 * i + 1] - 2.0 * e).abs() < 1e-12);
            assert!((panel[3 * i + 2] + e).abs() < 1e-12);
        }
    }
}
