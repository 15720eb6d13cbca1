//! The nine focus measures of `../shared/spec/focus-measures.md`, exactly as
//! defined there, on 8- and 16-bit views (a whole frame, or an ROI cut with
//! [`GrayImage::crop`]).
//!
//! Notation of the spec: `I(x, y)` the gray value, `x` in `0..W`, `y` in `0..H`,
//! `N = W * H`, `mu = (1/N) sum I`; the interior is `1 <= x <= W-2`,
//! `1 <= y <= H-2` with `Ni = (W-2)(H-2)` pixels. No border padding: a measure
//! is computed only where its stencil fits, so a view smaller than 3x3 is
//! [`VisionError::TooSmall`], never a NaN.
//!
//! How: the eight spatial measures come from one sweep down the rows with a
//! three-row window ([`measure_spatial`]). Every sum is an exact integer (8-bit:
//! `i32` lanes over chunks of [`CHUNK`] pixels, which the compiler vectorises,
//! added into `i128`/`u128` totals; 16-bit: `i64` per row into the same totals),
//! and each measure is one division of exact integers at the end, so the `f64`
//! result is the definition rounded, to within a few ulp. Variances use
//! `(n * sum(v^2) - sum(v)^2) / n^2` in integers, which has no cancellation.
//! `spectral` needs a DFT ([`spectral`], rustfft, `f64`).

use std::fmt;
use std::str::FromStr;
use std::sync::Arc;

use rustfft::num_complex::Complex;
use rustfft::{Fft, FftPlanner};

use super::image::{GrayImage, Rows, RowsView};
use super::VisionError;

/// Pixels per chunk of the 8-bit kernels: the largest per-pixel term (Tenengrad,
/// `Gx^2 + Gy^2 <= 2 * 1020^2`) times this stays below `i32::MAX`.
pub const CHUNK: usize = 1024;

/// One of the nine focus measures; [`FocusMeasure::name`] is its JSON key.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum FocusMeasure {
    /// Histogram entropy, bits (seed paper 1, M1).
    Entropy,
    /// Population variance of the gray values.
    GrayVariance,
    /// Gray variance divided by the mean.
    NormalizedVariance,
    /// Variance of the 4-neighbour Laplacian over the interior (paper 1, M2).
    LaplacianVariance,
    /// Mean of Nayar's modified Laplacian over the interior (paper 1, M3).
    ModifiedLaplacian,
    /// Mean squared Sobel gradient over the interior (paper 1, M4).
    Tenengrad,
    /// Mean squared difference of pixels two columns apart.
    Brenner,
    /// Vollath's F4 autocorrelation.
    VollathF4,
    /// Power-weighted mean spatial frequency, cycles per pixel.
    Spectral,
}

impl FocusMeasure {
    /// Every measure, in the spec's order (also the order of CSV columns).
    pub const ALL: [FocusMeasure; 9] = [
        FocusMeasure::Entropy,
        FocusMeasure::GrayVariance,
        FocusMeasure::NormalizedVariance,
        FocusMeasure::LaplacianVariance,
        FocusMeasure::ModifiedLaplacian,
        FocusMeasure::Tenengrad,
        FocusMeasure::Brenner,
        FocusMeasure::VollathF4,
        FocusMeasure::Spectral,
    ];

    /// The spec's JSON key, e.g. `"laplacian_variance"`.
    pub const fn name(self) -> &'static str {
        match self {
            FocusMeasure::Entropy => "entropy",
            FocusMeasure::GrayVariance => "gray_variance",
            FocusMeasure::NormalizedVariance => "normalized_variance",
            FocusMeasure::LaplacianVariance => "laplacian_variance",
            FocusMeasure::ModifiedLaplacian => "modified_laplacian",
            FocusMeasure::Tenengrad => "tenengrad",
            FocusMeasure::Brenner => "brenner",
            FocusMeasure::VollathF4 => "vollath_f4",
            FocusMeasure::Spectral => "spectral",
        }
    }
}

impl fmt::Display for FocusMeasure {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// A name that is not one of the nine measures.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error(
    "unknown focus measure `{name}`; known: entropy, gray_variance, normalized_variance, \
     laplacian_variance, modified_laplacian, tenengrad, brenner, vollath_f4, spectral"
)]
pub struct UnknownMeasure {
    /// The name given.
    pub name: String,
}

impl FromStr for FocusMeasure {
    type Err = UnknownMeasure;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        FocusMeasure::ALL
            .into_iter()
            .find(|m| m.name() == s)
            .ok_or_else(|| UnknownMeasure { name: s.to_owned() })
    }
}

/// The eight spatial measures (all but `spectral`), from one pass.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct SpatialMeasures {
    /// `-sum_{p_k > 0} p_k log2 p_k` over 256 bins (`u8`: the value; `u16`: `v >> 8`), bits.
    pub entropy: f64,
    /// `(1/N) sum (I - mu)^2`.
    pub gray_variance: f64,
    /// `gray_variance / mu`, 0 when `mu == 0`.
    pub normalized_variance: f64,
    /// Population variance over the interior of `L = I(x-1,y) + I(x+1,y) + I(x,y-1) + I(x,y+1) - 4 I(x,y)`.
    pub laplacian_variance: f64,
    /// Mean over the interior of `|2I - I(x-1,y) - I(x+1,y)| + |2I - I(x,y-1) - I(x,y+1)|`.
    pub modified_laplacian: f64,
    /// Mean over the interior of `Gx^2 + Gy^2` (3x3 Sobel, x right, y down).
    pub tenengrad: f64,
    /// Mean over `x <= W-3`, all rows, of `(I(x+2,y) - I(x,y))^2`.
    pub brenner: f64,
    /// `(1/N) (sum_{x<=W-2} I(x,y) I(x+1,y) - sum_{x<=W-3} I(x,y) I(x+2,y))`.
    pub vollath_f4: f64,
}

impl SpatialMeasures {
    /// All nine, with `spectral` added.
    pub fn with_spectral(self, spectral: f64) -> FocusMeasures {
        FocusMeasures {
            entropy: self.entropy,
            gray_variance: self.gray_variance,
            normalized_variance: self.normalized_variance,
            laplacian_variance: self.laplacian_variance,
            modified_laplacian: self.modified_laplacian,
            tenengrad: self.tenengrad,
            brenner: self.brenner,
            vollath_f4: self.vollath_f4,
            spectral,
        }
    }
}

/// All nine focus measures of one view; serialised with the spec's JSON keys,
/// in the spec's order.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct FocusMeasures {
    /// See [`SpatialMeasures::entropy`].
    pub entropy: f64,
    /// See [`SpatialMeasures::gray_variance`].
    pub gray_variance: f64,
    /// See [`SpatialMeasures::normalized_variance`].
    pub normalized_variance: f64,
    /// See [`SpatialMeasures::laplacian_variance`].
    pub laplacian_variance: f64,
    /// See [`SpatialMeasures::modified_laplacian`].
    pub modified_laplacian: f64,
    /// See [`SpatialMeasures::tenengrad`].
    pub tenengrad: f64,
    /// See [`SpatialMeasures::brenner`].
    pub brenner: f64,
    /// See [`SpatialMeasures::vollath_f4`].
    pub vollath_f4: f64,
    /// `sum r |F|^2 / sum |F|^2` with `F = DFT2(I - mu)` and `r` the radial
    /// frequency (cycles per pixel); 0 when `sum |F|^2 == 0`.
    pub spectral: f64,
}

impl FocusMeasures {
    /// The value of measure `m`.
    pub fn get(&self, m: FocusMeasure) -> f64 {
        match m {
            FocusMeasure::Entropy => self.entropy,
            FocusMeasure::GrayVariance => self.gray_variance,
            FocusMeasure::NormalizedVariance => self.normalized_variance,
            FocusMeasure::LaplacianVariance => self.laplacian_variance,
            FocusMeasure::ModifiedLaplacian => self.modified_laplacian,
            FocusMeasure::Tenengrad => self.tenengrad,
            FocusMeasure::Brenner => self.brenner,
            FocusMeasure::VollathF4 => self.vollath_f4,
            FocusMeasure::Spectral => self.spectral,
        }
    }

    /// The nine values in the order of [`FocusMeasure::ALL`].
    pub fn values(&self) -> [f64; 9] {
        FocusMeasure::ALL.map(|m| self.get(m))
    }
}

/// All nine measures of `img` (plans the FFT afresh; use a [`FocusMeter`] over a
/// video).
pub fn measure_all(img: &GrayImage) -> Result<FocusMeasures, VisionError> {
    FocusMeter::new().measure_all(img)
}

/// The eight spatial measures of `img` in one pass over its pixels.
pub fn measure_spatial(img: &GrayImage) -> Result<SpatialMeasures, VisionError> {
    check_size(img)?;
    let mut sums = Sums::new(img.width(), img.height());
    match img.rows() {
        RowsView::U8(rows) => accumulate_u8(&rows, &mut sums),
        RowsView::U16(rows) => accumulate_wide(&rows, |v| usize::from(v >> 8), &mut sums),
    }
    Ok(sums.finish())
}

/// `entropy` alone (the histogram, no other sums).
pub fn entropy(img: &GrayImage) -> Result<f64, VisionError> {
    check_size(img)?;
    let mut hist = [[0u64; 256]; 4];
    match img.rows() {
        RowsView::U8(rows) => (0..rows.height).for_each(|y| histogram_u8(rows.row(y), &mut hist)),
        RowsView::U16(rows) => (0..rows.height).for_each(|y| {
            rows.row(y)
                .iter()
                .for_each(|&v| hist[0][usize::from(v >> 8)] += 1)
        }),
    }
    Ok(entropy_of(&merge_histograms(&hist), img.len()))
}

/// `spectral` alone (plans the FFT afresh; use a [`FocusMeter`] over a video).
pub fn spectral(img: &GrayImage) -> Result<f64, VisionError> {
    FocusMeter::new().spectral(img)
}

fn check_size(img: &GrayImage) -> Result<(), VisionError> {
    if img.width() < 3 || img.height() < 3 {
        return Err(VisionError::TooSmall {
            width: img.width(),
            height: img.height(),
        });
    }
    Ok(())
}

/// Exact integer sums over one view, in the spec's terms.
#[derive(Debug, Clone)]
struct Sums {
    width: usize,
    height: usize,
    /// Four interleaved histograms (fewer store-to-load stalls), merged at the end.
    hist: [[u64; 256]; 4],
    /// `sum I`, all pixels.
    sum: u128,
    /// `sum I^2`, all pixels.
    sum_sq: u128,
    /// `sum (I(x+2,y) - I(x,y))^2`, `x <= W-3`.
    brenner: u128,
    /// `sum I(x)I(x+1) - sum I(x)I(x+2)` (Vollath F4 numerator).
    vollath: i128,
    /// `sum L` over the interior.
    lap: i128,
    /// `sum L^2` over the interior.
    lap_sq: u128,
    /// `sum` of the modified Laplacian over the interior.
    modlap: u128,
    /// `sum Gx^2 + Gy^2` over the interior.
    teng: u128,
}

impl Sums {
    fn new(width: usize, height: usize) -> Self {
        Sums {
            width,
            height,
            hist: [[0; 256]; 4],
            sum: 0,
            sum_sq: 0,
            brenner: 0,
            vollath: 0,
            lap: 0,
            lap_sq: 0,
            modlap: 0,
            teng: 0,
        }
    }

    /// Each measure as one rounding of exact integers (see the module doc).
    fn finish(&self) -> SpatialMeasures {
        let n = (self.width * self.height) as u128;
        let ni = ((self.width - 2) * (self.height - 2)) as u128;
        let nb = ((self.width - 2) * self.height) as u128;
        let nf = n as f64;
        let nif = ni as f64;

        // N^2 var = N sum I^2 - (sum I)^2 >= 0 (Cauchy-Schwarz), exact.
        let gray_variance = (n * self.sum_sq - self.sum * self.sum) as f64 / (nf * nf);
        let normalized_variance = if self.sum == 0 {
            0.0
        } else {
            gray_variance / (self.sum as f64 / nf)
        };
        let lap_num = ni as i128 * self.lap_sq as i128 - self.lap * self.lap;
        SpatialMeasures {
            entropy: entropy_of(&merge_histograms(&self.hist), self.width * self.height),
            gray_variance,
            normalized_variance,
            laplacian_variance: lap_num as f64 / (nif * nif),
            modified_laplacian: self.modlap as f64 / nif,
            tenengrad: self.teng as f64 / nif,
            brenner: self.brenner as f64 / nb as f64,
            vollath_f4: self.vollath as f64 / nf,
        }
    }
}

fn merge_histograms(h: &[[u64; 256]; 4]) -> [u64; 256] {
    std::array::from_fn(|k| h[0][k] + h[1][k] + h[2][k] + h[3][k])
}

/// `-sum_{p_k > 0} p_k log2 p_k` with `p_k = count_k / n` (spec: `entropy`).
fn entropy_of(hist: &[u64; 256], n: usize) -> f64 {
    let n = n as f64;
    // Subtracting from +0 keeps a constant image at +0.0, not -0.0.
    hist.iter()
        .filter(|&&c| c > 0)
        .map(|&c| c as f64 / n)
        .fold(0.0, |h, p| h - p * p.log2())
}

/// Sweeps an 8-bit view: per row the whole-row sums, and for interior rows the
/// 3x3 stencils over (row above, row, row below).
fn accumulate_u8(rows: &Rows<u8>, s: &mut Sums) {
    for y in 0..rows.height {
        let mid = rows.row(y);
        histogram_u8(mid, &mut s.hist);
        let r = row_terms_u8(mid);
        s.sum += r.sum as u128;
        s.sum_sq += r.sum_sq as u128;
        s.brenner += r.brenner as u128;
        s.vollath += r.vollath as i128;
        if y >= 1 && y + 1 < rows.height {
            let t = interior_terms_u8(rows.row(y - 1), mid, rows.row(y + 1));
            s.lap += t.lap as i128;
            s.lap_sq += t.lap_sq as u128;
            s.modlap += t.modlap as u128;
            s.teng += t.teng as u128;
        }
    }
}

/// Counts one row into four interleaved histograms.
fn histogram_u8(row: &[u8], hist: &mut [[u64; 256]; 4]) {
    let mut quads = row.chunks_exact(4);
    for q in &mut quads {
        hist[0][usize::from(q[0])] += 1;
        hist[1][usize::from(q[1])] += 1;
        hist[2][usize::from(q[2])] += 1;
        hist[3][usize::from(q[3])] += 1;
    }
    for &v in quads.remainder() {
        hist[0][usize::from(v)] += 1;
    }
}

/// Whole-row sums of one 8-bit row.
#[derive(Debug, Default, Clone, Copy)]
struct RowTerms {
    sum: u64,
    sum_sq: u64,
    brenner: u64,
    vollath: i64,
}

/// `sum I`, `sum I^2`, the Brenner and Vollath F4 sums of one row (`W >= 3`).
fn row_terms_u8(row: &[u8]) -> RowTerms {
    let w = row.len();
    let mut t = RowTerms::default();
    for c in row.chunks(CHUNK) {
        // i16 products into i32: the pattern x86 multiplies with `pmaddwd`.
        let (mut s, mut sq) = (0i32, 0i32);
        for &v in c {
            let v = i16::from(v);
            s += i32::from(v);
            sq += i32::from(v) * i32::from(v);
        }
        t.sum += s as u64;
        t.sum_sq += sq as u64;
    }
    // Pairs two columns apart: x in 0..W-2.
    let mut lo = 0;
    while lo < w - 2 {
        let hi = (lo + CHUNK).min(w - 2);
        let (a, b, c) = (&row[lo..hi], &row[lo + 1..hi + 1], &row[lo + 2..hi + 2]);
        let (mut br, mut vo) = (0i32, 0i32);
        for ((&a, &b), &c) in a.iter().zip(b).zip(c) {
            let (a, b, c) = (i16::from(a), i16::from(b), i16::from(c));
            let d = c - a;
            br += i32::from(d) * i32::from(d);
            // I(x)I(x+1) - I(x)I(x+2) for x <= W-3; the x = W-2 product is added below.
            vo += i32::from(a) * i32::from(b - c);
        }
        t.brenner += br as u64;
        t.vollath += i64::from(vo);
        lo = hi;
    }
    t.vollath += i64::from(row[w - 2]) * i64::from(row[w - 1]);
    t
}

/// Interior sums of one 8-bit row `m` between `u` (above) and `d` (below).
#[derive(Debug, Default, Clone, Copy)]
struct InteriorTerms {
    lap: i64,
    lap_sq: u64,
    modlap: u64,
    teng: u64,
}

/// Laplacian, modified Laplacian and Tenengrad sums over `x in 1..=W-2` of row
/// `m` (three rows of equal length `W >= 3`).
fn interior_terms_u8(u: &[u8], m: &[u8], d: &[u8]) -> InteriorTerms {
    let n = m.len() - 2;
    let mut t = InteriorTerms::default();
    let mut lo = 0;
    while lo < n {
        let hi = (lo + CHUNK).min(n);
        let c = stencil_chunk_u8([&u[lo..hi + 2], &m[lo..hi + 2], &d[lo..hi + 2]], hi - lo);
        t.lap += i64::from(c[0]);
        t.lap_sq += c[1] as u64;
        t.modlap += c[2] as u64;
        t.teng += c[3] as u64;
        lo = hi;
    }
    t
}

/// The 3x3 stencils for `len` output pixels; each row slice is `len + 2` long.
/// Returns `[sum L, sum L^2, sum modified Laplacian, sum Gx^2 + Gy^2]`, each
/// within `i32` because `len <= CHUNK`.
#[inline]
fn stencil_chunk_u8(rows: [&[u8]; 3], len: usize) -> [i32; 4] {
    let [u, m, d] = rows;
    // Nine equal-length shifted slices: the loop below has no bounds checks.
    let (ul, uc, ur) = (&u[..len], &u[1..len + 1], &u[2..len + 2]);
    let (ml, mc, mr) = (&m[..len], &m[1..len + 1], &m[2..len + 2]);
    let (dl, dc, dr) = (&d[..len], &d[1..len + 1], &d[2..len + 2]);
    let (mut lap, mut lap_sq, mut modlap, mut teng) = (0i32, 0i32, 0i32, 0i32);
    for i in 0..len {
        // Every intermediate fits in i16 (|L|, |Gx|, |Gy| <= 1020).
        let (ul, uc, ur) = (i16::from(ul[i]), i16::from(uc[i]), i16::from(ur[i]));
        let (ml, mc, mr) = (i16::from(ml[i]), i16::from(mc[i]), i16::from(mr[i]));
        let (dl, dc, dr) = (i16::from(dl[i]), i16::from(dc[i]), i16::from(dr[i]));
        let l = ml + mr + uc + dc - 4 * mc;
        lap += i32::from(l);
        lap_sq += i32::from(l) * i32::from(l);
        modlap += i32::from((2 * mc - ml - mr).abs()) + i32::from((2 * mc - uc - dc).abs());
        let gx = (ur - ul) + 2 * (mr - ml) + (dr - dl);
        let gy = (dl + 2 * dc + dr) - (ul + 2 * uc + ur);
        teng += i32::from(gx) * i32::from(gx) + i32::from(gy) * i32::from(gy);
    }
    [lap, lap_sq, modlap, teng]
}

/// Sweeps a view of any integer pixel type with `i64` arithmetic per row (the
/// 16-bit path; also the reference the 8-bit kernels are tested against).
fn accumulate_wide<T: Copy + Into<i64>>(rows: &Rows<T>, bin: impl Fn(T) -> usize, s: &mut Sums) {
    let w = rows.width;
    for y in 0..rows.height {
        let mid = rows.row(y);
        let (mut sum, mut sum_sq, mut br, mut vo) = (0i64, 0i64, 0i64, 0i64);
        for &v in mid {
            s.hist[0][bin(v)] += 1;
            let v: i64 = v.into();
            sum += v;
            sum_sq += v * v;
        }
        for x in 0..w - 2 {
            let (a, b, c): (i64, i64, i64) = (mid[x].into(), mid[x + 1].into(), mid[x + 2].into());
            br += (c - a) * (c - a);
            vo += a * b - a * c;
        }
        vo += mid[w - 2].into() * mid[w - 1].into();
        s.sum += sum as u128;
        s.sum_sq += sum_sq as u128;
        s.brenner += br as u128;
        s.vollath += i128::from(vo);
        if y == 0 || y + 1 == rows.height {
            continue;
        }
        let (up, down) = (rows.row(y - 1), rows.row(y + 1));
        let (mut lap, mut lap_sq, mut modlap, mut teng) = (0i64, 0i64, 0i64, 0i64);
        for x in 1..w - 1 {
            let p = |r: &[T], x: usize| -> i64 { r[x].into() };
            let (ul, uc, ur) = (p(up, x - 1), p(up, x), p(up, x + 1));
            let (ml, mc, mr) = (p(mid, x - 1), p(mid, x), p(mid, x + 1));
            let (dl, dc, dr) = (p(down, x - 1), p(down, x), p(down, x + 1));
            let l = ml + mr + uc + dc - 4 * mc;
            lap += l;
            lap_sq += l * l;
            modlap += (2 * mc - ml - mr).abs() + (2 * mc - uc - dc).abs();
            let gx = (ur - ul) + 2 * (mr - ml) + (dr - dl);
            let gy = (dl + 2 * dc + dr) - (ul + 2 * uc + ur);
            teng += gx * gx + gy * gy;
        }
        s.lap += i128::from(lap);
        s.lap_sq += lap_sq as u128;
        s.modlap += modlap as u128;
        s.teng += teng as u128;
    }
}

/// Computes the focus measures frame after frame, keeping the FFT plans and
/// buffers of `spectral` between frames (frames of one size reuse everything).
pub struct FocusMeter {
    planner: FftPlanner<f64>,
    /// Row-pair spectra, `ceil(H/2)` rows of `W`.
    rows: Vec<Complex<f64>>,
    /// The half spectrum, column-major: `W/2 + 1` columns of `H`.
    cols: Vec<Complex<f64>>,
    scratch: Vec<Complex<f64>>,
}

impl fmt::Debug for FocusMeter {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("FocusMeter").finish_non_exhaustive()
    }
}

impl Default for FocusMeter {
    fn default() -> Self {
        Self::new()
    }
}

impl FocusMeter {
    /// A meter with no plans yet.
    pub fn new() -> Self {
        FocusMeter {
            planner: FftPlanner::new(),
            rows: Vec::new(),
            cols: Vec::new(),
            scratch: Vec::new(),
        }
    }

    /// All nine measures of `img`.
    pub fn measure_all(&mut self, img: &GrayImage) -> Result<FocusMeasures, VisionError> {
        let spatial = measure_spatial(img)?;
        Ok(spatial.with_spectral(self.spectral(img)?))
    }

    /// The spec's `spectral`: `F = DFT2(I - mu)` over the whole view,
    /// `r(u,v) = sqrt(fu^2 + fv^2)` with `fu`, `fv` as numpy's `fftfreq(W)`,
    /// `fftfreq(H)`; `sum r |F|^2 / sum |F|^2`, 0 when `sum |F|^2 == 0`.
    ///
    /// The input is real, so two rows go through one complex FFT (as real and
    /// imaginary part) and only the columns `u = 0..=W/2` are transformed:
    /// `|F(W-u, H-v)| = |F(u, v)|` and `r` is even in both frequencies, so each
    /// column `0 < u < W/2` stands for itself and its mirror (weight 2).
    pub fn spectral(&mut self, img: &GrayImage) -> Result<f64, VisionError> {
        check_size(img)?;
        let (w, h) = (img.width(), img.height());
        let pairs = h.div_ceil(2);
        let half = w / 2 + 1;
        let row_fft = self.planner.plan_fft_forward(w);
        let col_fft = self.planner.plan_fft_forward(h);
        let scratch_len = row_fft
            .get_inplace_scratch_len()
            .max(col_fft.get_inplace_scratch_len());

        self.rows.clear();
        self.rows.resize(pairs * w, Complex::new(0.0, 0.0));
        self.cols.clear();
        self.cols.resize(half * h, Complex::new(0.0, 0.0));
        self.scratch.resize(scratch_len, Complex::new(0.0, 0.0));

        match img.rows() {
            RowsView::U8(r) => pack_row_pairs(&r, &mut self.rows),
            RowsView::U16(r) => pack_row_pairs(&r, &mut self.rows),
        }
        process(&row_fft, &mut self.rows, &mut self.scratch);

        // Split each pair's spectrum Z = A + iB into A = (Z[u] + conj Z[W-u]) / 2
        // and B = (Z[u] - conj Z[W-u]) / 2i, written column-major.
        for (k, z) in self.rows.chunks_exact(w).enumerate() {
            for u in 0..half {
                let zu = z[u];
                let zm = z[(w - u) % w].conj();
                let a = (zu + zm) * 0.5;
                let b = (zu - zm) * Complex::new(0.0, -0.5);
                self.cols[u * h + 2 * k] = a;
                if 2 * k + 1 < h {
                    self.cols[u * h + 2 * k + 1] = b;
                }
            }
        }
        process(&col_fft, &mut self.cols, &mut self.scratch);

        let fv2: Vec<f64> = (0..h).map(|v| abs_fftfreq(v, h).powi(2)).collect();
        let (mut num, mut den) = (0.0f64, 0.0f64);
        for (u, col) in self.cols.chunks_exact(h).enumerate() {
            let fu2 = abs_fftfreq(u, w).powi(2);
            let mirrored = u != 0 && 2 * u != w;
            let weight = if mirrored { 2.0 } else { 1.0 };
            let (mut cn, mut cd) = (0.0, 0.0);
            for (f, &fv2) in col.iter().zip(&fv2) {
                let p = f.norm_sqr();
                cn += (fu2 + fv2).sqrt() * p;
                cd += p;
            }
            num += weight * cn;
            den += weight * cd;
        }
        Ok(if den == 0.0 { 0.0 } else { num / den })
    }
}

fn process(fft: &Arc<dyn Fft<f64>>, buf: &mut [Complex<f64>], scratch: &mut [Complex<f64>]) {
    fft.process_with_scratch(buf, &mut scratch[..fft.get_inplace_scratch_len()]);
}

/// `|fftfreq(n)[k]|`: `min(k, n - k) / n` cycles per pixel.
fn abs_fftfreq(k: usize, n: usize) -> f64 {
    k.min(n - k) as f64 / n as f64
}

/// Rows `2k` and `2k + 1` minus the mean as the real and imaginary parts of row
/// `k` of `out` (the imaginary part 0 for a last, unpaired row).
fn pack_row_pairs<T: Copy + Into<f64>>(rows: &Rows<T>, out: &mut [Complex<f64>]) {
    let (w, h) = (rows.width, rows.height);
    // The exact integer sum, so that a constant image gives exactly I - mu = 0.
    let total: f64 = (0..h)
        .map(|y| rows.row(y).iter().map(|&v| v.into()).sum::<f64>())
        .sum();
    let mu = total / (w * h) as f64;
    for (k, dst) in out.chunks_exact_mut(w).enumerate() {
        let re = rows.row(2 * k);
        match (2 * k + 1 < h).then(|| rows.row(2 * k + 1)) {
            Some(im) => {
                for ((d, &a), &b) in dst.iter_mut().zip(re).zip(im) {
                    *d = Complex::new(a.into() - mu, b.into() - mu);
                }
            }
            None => {
                for (d, &a) in dst.iter_mut().zip(re) {
                    *d = Complex::new(a.into() - mu, 0.0);
                }
            }
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::vision::image::Pixels;
    use crate::vision::test_images::{disc_u8, gradient_u16, random_u16, random_u8};
    use crate::vision::Roi;
    use proptest::prelude::*;

    pub(crate) use crate::vision::test_images::Lcg;

    // Printed by host/tests/data/focus_reference.py (numpy 2.4.6).
    // (image, checksum sum((i + 1) * p_i), [entropy, gray_variance, normalized_variance,
    //  laplacian_variance, modified_laplacian, tenengrad, brenner, vollath_f4, spectral])
    const REFERENCE: [(&str, u128, [f64; 9]); 7] = [
        (
            "random_u8(17, 13, 1)",
            3079059,
            [
                7.155262118087698,
                4938.229356483283,
                39.286824139918835,
                108172.20606060605,
                301.8060606060606,
                106625.58787878788,
                9811.179487179486,
                447.73755656108597,
                0.40199833899792664,
            ],
        ),
        (
            "random_u8(1100, 4, 2)",
            1224435056,
            [
                7.955499461432916,
                5423.746090702479,
                42.60586586331354,
                112100.76334766639,
                303.07377049180326,
                127145.40255009108,
                10956.057377049181,
                82.90386363636364,
                0.39266765994001857,
            ],
        ),
        (
            "disc_u8(40, 31, 3)",
            76942656,
            [
                5.918872564478347,
                2996.18495057232,
                31.643551134568405,
                3460.0437720890245,
                26.66878402903811,
                26029.74773139746,
                998.4337860780985,
                330.9129032258065,
                0.06413061180317693,
            ],
        ),
        (
            "gradient_u16(33, 24, 4)",
            11450355384,
            [
                7.44310944994108,
                171909809.04545295,
                5276.5038852588705,
                29285081.823358934,
                4893.061583577713,
                179278464.93255132,
                8817377.842741935,
                45269190.984848484,
                0.07906667396887984,
            ],
        ),
        (
            "random_u16(23, 19, 5)",
            3218239112,
            [
                7.525017854156357,
                362916509.2201457,
                11125.749770932369,
                7220045525.866645,
                77022.37254901961,
                8205407107.887955,
                739448862.5162908,
                43437601.67048055,
                0.3885534596166276,
            ],
        ),
        (
            "constant_u8(9, 7, 77)",
            155232,
            [-0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 658.7777777777778, 0.0],
        ),
        (
            "random_u8(3, 3, 6)",
            7004,
            [
                3.169925001442312,
                5069.135802469135,
                35.311317509459926,
                0.0,
                452.0,
                32264.0,
                13505.333333333334,
                8374.222222222223,
                0.4336457835838957,
            ],
        ),
    ];

    /// An owned test image.
    enum Owned {
        U8(usize, usize, Vec<u8>),
        U16(usize, usize, Vec<u16>),
    }

    impl Owned {
        fn view(&self) -> GrayImage<'_> {
            match self {
                Owned::U8(w, h, p) => GrayImage::new_u8(*w, *h, p).unwrap(),
                Owned::U16(w, h, p) => GrayImage::new_u16(*w, *h, p).unwrap(),
            }
        }

        fn checksum(&self) -> u128 {
            let f = |i: usize, v: u16| (i as u128 + 1) * u128::from(v);
            match self {
                Owned::U8(_, _, p) => p.iter().enumerate().map(|(i, &v)| f(i, v.into())).sum(),
                Owned::U16(_, _, p) => p.iter().enumerate().map(|(i, &v)| f(i, v)).sum(),
            }
        }
    }

    /// The image a reference row names, from the same generator as the script.
    fn generate(name: &str) -> Owned {
        match name {
            "random_u8(17, 13, 1)" => Owned::U8(17, 13, random_u8(17, 13, 1)),
            "random_u8(1100, 4, 2)" => Owned::U8(1100, 4, random_u8(1100, 4, 2)),
            "disc_u8(40, 31, 3)" => Owned::U8(40, 31, disc_u8(40, 31, 3)),
            "gradient_u16(33, 24, 4)" => Owned::U16(33, 24, gradient_u16(33, 24, 4)),
            "random_u16(23, 19, 5)" => Owned::U16(23, 19, random_u16(23, 19, 5)),
            "constant_u8(9, 7, 77)" => Owned::U8(9, 7, vec![77; 63]),
            "random_u8(3, 3, 6)" => Owned::U8(3, 3, random_u8(3, 3, 6)),
            other => panic!("no generator for {other}"),
        }
    }

    /// Relative error, absolute where the reference is 0.
    fn rel_err(got: f64, want: f64) -> f64 {
        if want == 0.0 {
            got.abs()
        } else {
            ((got - want) / want).abs()
        }
    }

    #[test]
    fn every_measure_matches_numpy_to_1e_6_relative() {
        let mut worst = [0.0f64; 9];
        for (name, checksum, want) in REFERENCE {
            let img = generate(name);
            assert_eq!(img.checksum(), checksum, "{name}: not the script's pixels");
            let got = measure_all(&img.view()).unwrap().values();
            for (k, m) in FocusMeasure::ALL.iter().enumerate() {
                let e = rel_err(got[k], want[k]);
                assert!(
                    e <= 1e-6,
                    "{name} {m}: {} vs numpy {} (rel {e:e})",
                    got[k],
                    want[k]
                );
                assert!(
                    got[k].is_finite() && !got[k].is_sign_negative(),
                    "{name} {m}: {}",
                    got[k]
                );
                worst[k] = worst[k].max(e);
            }
        }
        // `cargo test -- --nocapture` shows how close: the report quotes these.
        for (m, e) in FocusMeasure::ALL.iter().zip(worst) {
            println!("max relative error vs numpy, {m}: {e:e}");
        }
    }

    #[test]
    fn json_keys_are_the_spec_names_in_order() {
        let img = generate("random_u8(17, 13, 1)");
        let m = measure_all(&img.view()).unwrap();
        let v = serde_json::to_value(m).unwrap();
        let keys: Vec<&str> = v.as_object().unwrap().keys().map(String::as_str).collect();
        let names: Vec<&str> = FocusMeasure::ALL.iter().map(|m| m.name()).collect();
        assert_eq!(keys, names);
        for (k, n) in names.iter().enumerate() {
            assert_eq!(v[n].as_f64(), Some(m.values()[k]));
            assert_eq!(n.parse::<FocusMeasure>(), Ok(FocusMeasure::ALL[k]));
        }
        let e = "sharpness".parse::<FocusMeasure>().unwrap_err();
        assert!(e.to_string().contains("sharpness") && e.to_string().contains("tenengrad"));
    }

    #[test]
    fn frames_without_an_interior_are_an_error_not_nan() {
        let px = [7u8; 12];
        for (w, h) in [(2, 3), (3, 2), (12, 1), (1, 12), (2, 2)] {
            let img = GrayImage::new_u8(w, h, &px[..w * h]).unwrap();
            let want = VisionError::TooSmall {
                width: w,
                height: h,
            };
            assert_eq!(measure_all(&img), Err(want.clone()));
            assert_eq!(measure_spatial(&img), Err(want.clone()));
            assert_eq!(spectral(&img), Err(want.clone()));
            assert_eq!(entropy(&img), Err(want));
        }
        let e = measure_all(&GrayImage::new_u8(12, 1, &px).unwrap()).unwrap_err();
        assert!(
            e.to_string().contains("12x1 px") && e.to_string().contains("3x3"),
            "{e}"
        );
        // 3x3 has a one-pixel interior.
        let px = [1u8, 2, 3, 4, 9, 6, 7, 8, 5];
        let m = measure_all(&GrayImage::new_u8(3, 3, &px).unwrap()).unwrap();
        // L = 2 + 8 + 4 + 6 - 36 = -16: one value, variance 0.
        assert_eq!(m.laplacian_variance, 0.0);
        assert_eq!(
            m.modified_laplacian,
            f64::from((18 - 4 - 6i32).abs() + (18 - 2 - 8i32).abs())
        );
        // Gx = (3-1) + 2(6-4) + (5-7) = 4, Gy = (7+16+5) - (1+4+3) = 20.
        assert_eq!(m.tenengrad, 16.0 + 400.0);
    }

    #[test]
    fn constant_images_have_no_contrast() {
        for v in [0u16, 77, 255] {
            let px8 = vec![v as u8; 30 * 20];
            let px16 = vec![v * 257; 30 * 20];
            for img in [
                GrayImage::new_u8(30, 20, &px8).unwrap(),
                GrayImage::new_u16(30, 20, &px16).unwrap(),
            ] {
                let m = measure_all(&img).unwrap();
                for (k, name) in FocusMeasure::ALL.iter().enumerate() {
                    if *name != FocusMeasure::VollathF4 {
                        assert_eq!(m.values()[k].to_bits(), 0.0f64.to_bits(), "{name} of {v}");
                    }
                }
                // F4 of a constant c: (H (W-1) - H (W-2)) c^2 / N = c^2 / W.
                let c = f64::from(img.get(0, 0).unwrap());
                assert!(rel_err(m.vollath_f4, c * c / 30.0) < 1e-12);
            }
        }
    }

    #[test]
    fn constant_rows_or_columns_zero_the_matching_terms() {
        // Each row constant (values vary down the image): no horizontal detail.
        let (w, h) = (19, 11);
        let rows: Vec<u8> = (0..w * h).map(|i| ((i / w) * 23 % 256) as u8).collect();
        let m = measure_all(&GrayImage::new_u8(w, h, &rows).unwrap()).unwrap();
        assert_eq!(m.brenner, 0.0);
        assert!(m.gray_variance > 0.0 && m.tenengrad > 0.0);
        // Each column constant: the vertical terms vanish, so Gy = 0 and
        // Tenengrad is the mean of Gx^2 = (4 (I(x+1) - I(x-1)))^2.
        let cols: Vec<u8> = (0..w * h).map(|i| ((i % w) * 13 % 256) as u8).collect();
        let img = GrayImage::new_u8(w, h, &cols).unwrap();
        let m = measure_all(&img).unwrap();
        let row = img.row_u8(0).unwrap();
        let gx2: f64 = (1..w - 1)
            .map(|x| (4.0 * (f64::from(row[x + 1]) - f64::from(row[x - 1]))).powi(2))
            .sum::<f64>()
            / (w - 2) as f64;
        assert!(rel_err(m.tenengrad, gx2) < 1e-12);
    }

    #[test]
    fn spectral_of_a_pure_cosine_is_its_frequency() {
        let (w, h) = (64, 12);
        for k in [1usize, 5, 13] {
            let px: Vec<u16> = (0..w * h)
                .map(|i| {
                    let x = (i % w) as f64;
                    let phase = std::f64::consts::TAU * k as f64 * x / w as f64;
                    (30000.0 + 20000.0 * phase.cos()).round() as u16
                })
                .collect();
            let s = spectral(&GrayImage::new_u16(w, h, &px).unwrap()).unwrap();
            assert!((s - k as f64 / w as f64).abs() < 1e-6, "k {k}: {s}");
        }
    }

    #[test]
    fn an_roi_view_measures_like_a_copy() {
        let (w, h) = (50, 40);
        let px = random_u16(w, h, 9);
        let img = GrayImage::new_u16(w, h, &px).unwrap();
        let roi = Roi::new(7, 5, 21, 17);
        let copy: Vec<u16> = (roi.y..roi.y + roi.height)
            .flat_map(|y| px[y * w + roi.x..y * w + roi.x + roi.width].iter().copied())
            .collect();
        let a = measure_all(&img.crop(roi).unwrap()).unwrap();
        let b = measure_all(&GrayImage::new_u16(21, 17, &copy).unwrap()).unwrap();
        assert_eq!(a, b);
    }

    #[test]
    fn a_meter_reused_over_sizes_gives_the_same_as_a_fresh_one() {
        let mut meter = FocusMeter::new();
        for name in [
            "random_u8(17, 13, 1)",
            "gradient_u16(33, 24, 4)",
            "random_u8(17, 13, 1)",
        ] {
            let img = generate(name);
            assert_eq!(
                meter.measure_all(&img.view()).unwrap(),
                measure_all(&img.view()).unwrap()
            );
        }
    }

    #[test]
    fn entropy_alone_equals_the_one_pass_value() {
        for (name, _, _) in REFERENCE {
            let img = generate(name);
            let v = img.view();
            assert_eq!(
                entropy(&v).unwrap(),
                measure_spatial(&v).unwrap().entropy,
                "{name}"
            );
        }
    }

    /// The exact sums of the 8-bit fast path and of the i64 reference path.
    fn both_paths(w: usize, h: usize, px: &[u8]) -> (Sums, Sums) {
        let img = GrayImage::new_u8(w, h, px).unwrap();
        let RowsView::U8(rows) = img.rows() else {
            unreachable!()
        };
        let mut fast = Sums::new(w, h);
        accumulate_u8(&rows, &mut fast);
        let mut wide = Sums::new(w, h);
        accumulate_wide(&rows, usize::from, &mut wide);
        fast.hist = [merge_histograms(&fast.hist), [0; 256], [0; 256], [0; 256]];
        (fast, wide)
    }

    fn assert_same_sums(a: &Sums, b: &Sums) {
        assert_eq!(a.hist, b.hist);
        assert_eq!(
            (a.sum, a.sum_sq, a.brenner, a.vollath, a.lap, a.lap_sq, a.modlap, a.teng),
            (b.sum, b.sum_sq, b.brenner, b.vollath, b.lap, b.lap_sq, b.modlap, b.teng)
        );
    }

    #[test]
    fn the_8_bit_kernels_survive_extreme_images_longer_than_a_chunk() {
        // 0/255 patterns maximise every term: checkerboard (|L| = 1020), stripes two
        // wide (Brenner, Vollath) and a step (Sobel |Gx| = 1020).
        let w = 2 * CHUNK + 37;
        let h = 5;
        let patterns: [fn(usize, usize) -> bool; 4] = [
            |x, y| (x + y) % 2 == 0,
            |x, _| (x / 2) % 2 == 0,
            |x, _| x % (CHUNK + 3) > 500,
            |x, y| (x % 7 + y) % 3 == 0,
        ];
        for p in patterns {
            let px: Vec<u8> = (0..w * h)
                .map(|i| if p(i % w, i / w) { 255 } else { 0 })
                .collect();
            let (fast, wide) = both_paths(w, h, &px);
            assert_same_sums(&fast, &wide);
        }
    }

    #[test]
    fn an_8_bit_image_as_16_bit_gives_the_same_measures_but_entropy() {
        let (w, h) = (37, 23);
        let px = random_u8(w, h, 11);
        let px16: Vec<u16> = px.iter().map(|&v| u16::from(v)).collect();
        let a = measure_all(&GrayImage::new_u8(w, h, &px).unwrap()).unwrap();
        let b = measure_all(&GrayImage::new_u16(w, h, &px16).unwrap()).unwrap();
        assert_eq!(b.entropy, 0.0, "all values < 256 fall in bin 0");
        assert_eq!(
            FocusMeasures {
                entropy: a.entropy,
                ..b
            },
            a
        );
        // Scaled by 256 the histogram bins are the 8-bit values again.
        let px16: Vec<u16> = px.iter().map(|&v| u16::from(v) << 8).collect();
        let c = measure_all(&GrayImage::new_u16(w, h, &px16).unwrap()).unwrap();
        assert_eq!(c.entropy, a.entropy);
        assert!(rel_err(c.gray_variance, a.gray_variance * 65536.0) < 1e-12);
        assert!(rel_err(c.spectral, a.spectral) < 1e-12);
    }

    /// Transposes a `w x h` image.
    fn transpose<T: Copy>(w: usize, h: usize, px: &[T]) -> Vec<T> {
        (0..w * h).map(|i| px[(i % h) * w + i / h]).collect()
    }

    proptest! {
        #[test]
        fn fast_and_reference_sums_agree(
            (w, h, px) in (3usize..80, 3usize..9).prop_flat_map(|(w, h)| {
                (Just(w), Just(h), proptest::collection::vec(any::<u8>(), w * h))
            })
        ) {
            let (fast, wide) = both_paths(w, h, &px);
            assert_same_sums(&fast, &wide);
        }

        #[test]
        fn offsets_flips_and_transposes_leave_what_they_should(
            (w, h, px) in (3usize..24, 3usize..24).prop_flat_map(|(w, h)| {
                (Just(w), Just(h), proptest::collection::vec(0u8..=127, w * h))
            }),
            offset in 1u8..=128,
        ) {
            let m = measure_all(&GrayImage::new_u8(w, h, &px).unwrap()).unwrap();
            // Adding a constant: every contrast measure stays, up to rounding.
            let shifted: Vec<u8> = px.iter().map(|&v| v + offset).collect();
            let s = measure_all(&GrayImage::new_u8(w, h, &shifted).unwrap()).unwrap();
            for k in [FocusMeasure::Entropy, FocusMeasure::GrayVariance, FocusMeasure::LaplacianVariance,
                      FocusMeasure::ModifiedLaplacian, FocusMeasure::Tenengrad, FocusMeasure::Brenner] {
                prop_assert_eq!(s.get(k), m.get(k), "{}", k);
            }
            prop_assert!((s.spectral - m.spectral).abs() <= 1e-9 * m.spectral.max(1e-300));
            // Doubling: variances x4, mean-absolute measures x2, the frequency stays.
            let doubled: Vec<u8> = px.iter().map(|&v| 2 * v).collect();
            let d = measure_all(&GrayImage::new_u8(w, h, &doubled).unwrap()).unwrap();
            prop_assert_eq!(d.gray_variance, 4.0 * m.gray_variance);
            prop_assert_eq!(d.tenengrad, 4.0 * m.tenengrad);
            prop_assert_eq!(d.modified_laplacian, 2.0 * m.modified_laplacian);
            prop_assert!(rel_err(d.normalized_variance, 2.0 * m.normalized_variance) < 1e-12);
            prop_assert!(rel_err(d.spectral, m.spectral) < 1e-9);
            // Mirror left-right: every measure is symmetric in x.
            let flipped: Vec<u8> = px.chunks(w).flat_map(|r| r.iter().rev().copied()).collect();
            let f = measure_all(&GrayImage::new_u8(w, h, &flipped).unwrap()).unwrap();
            for k in FocusMeasure::ALL {
                prop_assert!(rel_err(f.get(k), m.get(k)) < 1e-9, "{}", k);
            }
            // Transpose: the isotropic stencils and the spectrum do not care.
            let t = transpose(w, h, &px);
            let tm = measure_all(&GrayImage::new_u8(h, w, &t).unwrap()).unwrap();
            for k in [FocusMeasure::Entropy, FocusMeasure::GrayVariance, FocusMeasure::LaplacianVariance,
                      FocusMeasure::ModifiedLaplacian, FocusMeasure::Tenengrad] {
                prop_assert_eq!(tm.get(k), m.get(k), "{}", k);
            }
            prop_assert!(rel_err(tm.spectral, m.spectral) < 1e-9);
        }

        #[test]
        fn any_image_of_3x3_or_more_gives_finite_non_negative_values(
            (w, h, px) in (3usize..30, 3usize..30).prop_flat_map(|(w, h)| {
                (Just(w), Just(h), proptest::collection::vec(any::<u16>(), w * h))
            })
        ) {
            let img = GrayImage::with_stride(w, h, w, Pixels::U16(&px)).unwrap();
            let m = measure_all(&img).unwrap();
            for k in FocusMeasure::ALL {
                let v = m.get(k);
                // F4 can be negative (anti-correlated neighbours); nothing is NaN.
                prop_assert!(v.is_finite(), "{}", k);
                if k != FocusMeasure::VollathF4 {
                    prop_assert!(v >= 0.0, "{} = {}", k, v);
                }
            }
            prop_assert!(m.spectral <= 0.5f64.sqrt() + 1e-12);
            prop_assert!(m.entropy <= 8.0);
        }
    }
}
