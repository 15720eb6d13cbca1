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
//! How: the eight spatial measures come from one pass down the rows with a
//! three-row window (`row_pass.rs`) that collects exact integer sums; each
//! measure is then one division of exact integers, so the `f64` result is the
//! definition rounded, to within a few ulp. Variances use
//! `(n * sum(v^2) - sum(v)^2) / n^2` in integers, which has no cancellation.
//! `spectral` needs a DFT (`spectral.rs`, rustfft, `f64`).

use std::fmt;
use std::str::FromStr;

use super::image::{GrayImage, RowsView};
use super::row_pass::{histogram_u16, histogram_u8, row_pass_u16, row_pass_u8, Sums};
use super::spectral::Spectrum;
use super::VisionError;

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
    let sums = match img.rows() {
        RowsView::U8(rows) => row_pass_u8(&rows),
        RowsView::U16(rows) => row_pass_u16(&rows),
    };
    Ok(finish(&sums))
}

/// `entropy` alone (the histogram, no other sums).
pub fn entropy(img: &GrayImage) -> Result<f64, VisionError> {
    check_size(img)?;
    let hist = match img.rows() {
        RowsView::U8(rows) => histogram_u8(&rows),
        RowsView::U16(rows) => histogram_u16(&rows),
    };
    Ok(entropy_of(&hist, img.len()))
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

/// Each measure as one rounding of exact integers (see the module doc).
fn finish(s: &Sums) -> SpatialMeasures {
    let n = (s.width * s.height) as u128;
    let ni = ((s.width - 2) * (s.height - 2)) as u128;
    let nb = ((s.width - 2) * s.height) as u128;
    let nf = n as f64;
    let nif = ni as f64;

    // N^2 var = N sum I^2 - (sum I)^2 >= 0 (Cauchy-Schwarz), exact.
    let gray_variance = (n * s.sum_sq - s.sum * s.sum) as f64 / (nf * nf);
    let normalized_variance = if s.sum == 0 {
        0.0
    } else {
        gray_variance / (s.sum as f64 / nf)
    };
    let lap_num = ni as i128 * s.lap_sq as i128 - s.lap * s.lap;
    SpatialMeasures {
        entropy: entropy_of(&s.hist, s.width * s.height),
        gray_variance,
        normalized_variance,
        laplacian_variance: lap_num as f64 / (nif * nif),
        modified_laplacian: s.modlap as f64 / nif,
        tenengrad: s.teng as f64 / nif,
        brenner: s.brenner as f64 / nb as f64,
        vollath_f4: s.vollath as f64 / nf,
    }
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

/// Computes the focus measures frame after frame, keeping the FFT plans and
/// buffers of `spectral` between frames (frames of one size reuse everything).
#[derive(Debug)]
pub struct FocusMeter {
    spectrum: Spectrum,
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
            spectrum: Spectrum::new(),
        }
    }

    /// All nine measures of `img`.
    pub fn measure_all(&mut self, img: &GrayImage) -> Result<FocusMeasures, VisionError> {
        let spatial = measure_spatial(img)?;
        Ok(spatial.with_spectral(self.spectral(img)?))
    }

    /// The spec's `spectral` of `img` (see [`FocusMeasures::spectral`]).
    pub fn spectral(&mut self, img: &GrayImage) -> Result<f64, VisionError> {
        check_size(img)?;
        Ok(self.spectrum.spectral(img.rows()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vision::image::Pixels;
    use crate::vision::test_images::{disc_u8, gradient_u16, random_u16, random_u8};
    use crate::vision::Roi;
    use proptest::prelude::*;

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
