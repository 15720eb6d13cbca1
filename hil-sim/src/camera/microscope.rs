//! The validated camera: a [`CameraConfig`] plus everything derived from it once
//! (grid, FFT plans, pupil support, defocus phase tables, source points, vignetting).
//!
//! Owns the objective pupil: a hard stop at `|f| <= NA / lambda` in the sample-plane
//! spatial frequency (the coherent cutoff of an aberration-free objective; Goodman,
//! *Introduction to Fourier Optics*, 3rd ed., section 6.2). An oil objective whose NA
//! exceeds the medium index would collect supercritical (evanescent) light, which is not
//! modelled: the cutoff is then `n_medium / lambda`. Nothing here knows about scenes.

use std::sync::Arc;

use super::config::CameraConfig;
use super::error::CameraError;
use super::fft2::Fft2;
use super::illumination::{source_points, SourcePoint};
use super::propagation::Grid;

/// The grid on which each source's in-focus field is computed per frame.
///
/// The field is band-limited to the pupil (radius `R` bins) and its intensity to `2R`,
/// so a grid of at least `4R + 1` samples across the same field of view holds the
/// intensity without aliasing; when that is smaller than the frame (the 100x case:
/// 160 instead of 256), each source's field is computed there and the summed intensity
/// is Fourier-interpolated to the frame once (exact, not an approximation). Otherwise
/// (the 4x case, where the camera itself undersamples the intensity) it is the frame.
pub(crate) struct FieldGrid {
    pub(crate) width: usize,
    pub(crate) height: usize,
    pub(crate) fft: Fft2,
    /// The rows that hold pupil bins, ascending.
    pub(crate) rows: Vec<usize>,
    /// Per row in `rows`, where its bins start in `Optics::support` (which is in
    /// row-major order here too) and how many have non-negative and negative column
    /// frequencies: a row of the pupil disc is one run of signed bins, so they fill
    /// columns `0..n_pos` and `width - n_neg..width` of the row.
    pub(crate) row_spans: Vec<RowSpan>,
    /// Present when this grid is smaller than the frame.
    pub(crate) upsample: Option<Upsample>,
}

/// One spectrum row's pupil bins (see [`FieldGrid::row_spans`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct RowSpan {
    pub(crate) start: usize,
    pub(crate) n_pos: usize,
    pub(crate) n_neg: usize,
}

/// Fourier interpolation of the intensity from the field grid to the frame.
pub(crate) struct Upsample {
    /// `(field-grid index, frame index)` of every intensity frequency bin.
    pub(crate) map: Vec<(u32, u32)>,
    /// Half-open row ranges of the frame spectrum that `map` fills.
    pub(crate) rows: Vec<(usize, usize)>,
}

/// The smallest `n >= min` of the form `2^a 3^b 5^c` (fast for `rustfft`).
fn fft_friendly(min: usize) -> usize {
    (min.max(1)..)
        .find(|&n| {
            let mut m = n;
            for p in [2, 3, 5] {
                while m % p == 0 {
                    m /= p;
                }
            }
            m == 1
        })
        .unwrap_or(min)
}

/// Half-open runs of `true` in `used`.
fn runs(used: &[bool]) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    let mut start = None;
    for (i, &u) in used.iter().chain([false].iter()).enumerate() {
        match (u, start) {
            (true, None) => start = Some(i),
            (false, Some(s)) => {
                out.push((s, i));
                start = None;
            }
            _ => {}
        }
    }
    out
}

fn wrap(i: i64, n: usize) -> usize {
    i.rem_euclid(n as i64) as usize
}

/// A validated camera, cheap to clone.
#[derive(Clone)]
pub struct Microscope {
    pub(crate) config: CameraConfig,
    pub(crate) optics: Arc<Optics>,
}

impl std::fmt::Debug for Microscope {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Microscope")
            .field("config", &self.config)
            .field("sources", &self.optics.sources.len())
            .field("pupil_support", &self.optics.support.len())
            .finish()
    }
}

/// Tables shared by every renderer of one camera.
pub(crate) struct Optics {
    pub(crate) grid: Grid,
    pub(crate) fft: Fft2,
    /// Row-major indices of the frequency bins inside the pupil.
    pub(crate) support: Vec<u32>,
    /// For each support bin, its index into `key_kz` (bins at equal `|f|` share one).
    pub(crate) support_key: Vec<u32>,
    /// Shifted axial wavenumber `2 pi (sqrt((n/lambda)^2 - f^2) - n/lambda)`, rad/um,
    /// per distinct `|f|` in the pupil.
    pub(crate) key_kz: Vec<f64>,
    /// Where the per-frame fields are computed.
    pub(crate) field: FieldGrid,
    pub(crate) sources: Vec<SourcePoint>,
    /// Illumination non-uniformity over the frame, row-major, 1 at the centre.
    pub(crate) vignette: Vec<f32>,
    /// Where the frame sits in the simulated field (`grid`).
    pub(crate) frame: FrameWindow,
}

/// The frame's window in the simulated field: `width` x `height` samples from column
/// `x0`, row `y0` (the guard band is the rest).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct FrameWindow {
    pub(crate) width: usize,
    pub(crate) height: usize,
    pub(crate) x0: usize,
    pub(crate) y0: usize,
}

impl Microscope {
    /// Validates `config` and builds the tables.
    pub fn new(config: CameraConfig) -> Result<Self, CameraError> {
        config.validate()?;
        let dx = config.sample_um();
        // The simulated field: the frame plus its guard band, padded to a fast FFT size.
        let padded = |n: usize| match config.guard_px {
            0 => n,
            g => fft_friendly(n + 2 * g),
        };
        let grid = Grid {
            width: padded(config.width_px),
            height: padded(config.height_px),
            dx_um: dx,
            n_over_lambda: config.medium_index / config.wavelength_um,
            k0: 2.0 * std::f64::consts::PI / config.wavelength_um,
            medium_index: config.medium_index,
        };
        let pupil = config.na.min(config.medium_index) / config.wavelength_um;
        let nyquist = 0.5 / dx;
        if pupil > nyquist {
            return Err(CameraError::PupilUndersampled {
                pupil_cycles_per_um: pupil,
                nyquist_cycles_per_um: nyquist,
            });
        }
        let (w, h) = (grid.width, grid.height);

        // Bins at the same |f| share a defocus phase: key them by the exact integer
        // p^2 h^2 + q^2 w^2 (proportional to |f|^2 (w h dx)^2).
        let mut entries: Vec<(u64, u32)> = Vec::new();
        let mut bins: Vec<(i64, i64)> = Vec::new();
        for q in 0..h {
            let fy = grid.fy(q);
            for p in 0..w {
                let fx = grid.fx(p);
                if fx * fx + fy * fy <= pupil * pupil {
                    let (pi, qi) = (Grid::signed_bin(p, w), Grid::signed_bin(q, h));
                    let key = (pi * pi) as u64 * (h * h) as u64 + (qi * qi) as u64 * (w * w) as u64;
                    entries.push((key, (q * w + p) as u32));
                    bins.push((pi, qi));
                }
            }
        }
        let mut keys: Vec<u64> = entries.iter().map(|e| e.0).collect();
        keys.sort_unstable();
        keys.dedup();
        let scale = 1.0 / ((w * h) as f64 * dx).powi(2);
        let key_kz = keys
            .iter()
            .map(|&k| grid.kz_shifted(k as f64 * scale).unwrap_or(0.0))
            .collect();
        let support = entries.iter().map(|e| e.1).collect();
        let support_key = entries
            .iter()
            .map(|e| keys.binary_search(&e.0).unwrap_or(0) as u32)
            .collect();

        // The field grid: 4R + 1 samples per axis if that is smaller than the frame.
        let rx = bins.iter().map(|b| b.0.unsigned_abs()).max().unwrap_or(0) as usize;
        let ry = bins.iter().map(|b| b.1.unsigned_abs()).max().unwrap_or(0) as usize;
        let fw = fft_friendly(4 * rx + 1).min(w);
        let fh = fft_friendly(4 * ry + 1).min(h);
        let field_support: Vec<u32> = bins
            .iter()
            .map(|&(pi, qi)| (wrap(qi, fh) * fw + wrap(pi, fw)) as u32)
            .collect();
        let upsample = (fw < w || fh < h).then(|| {
            let (bx, by) = (2 * rx as i64, 2 * ry as i64);
            let mut map = Vec::new();
            let mut used = vec![false; h];
            for qi in -by..=by {
                used[wrap(qi, h)] = true;
                for pi in -bx..=bx {
                    map.push((
                        (wrap(qi, fh) * fw + wrap(pi, fw)) as u32,
                        (wrap(qi, h) * w + wrap(pi, w)) as u32,
                    ));
                }
            }
            Upsample {
                map,
                rows: runs(&used),
            }
        });
        debug_assert!(field_support.windows(2).all(|p| p[0] < p[1]));
        let (mut rows, mut row_spans) = (Vec::new(), Vec::<RowSpan>::new());
        for (k, (&i, &(pi, _))) in field_support.iter().zip(&bins).enumerate() {
            let r = i as usize / fw;
            if rows.last() != Some(&r) {
                rows.push(r);
                row_spans.push(RowSpan {
                    start: k,
                    n_pos: 0,
                    n_neg: 0,
                });
            }
            if let Some(span) = row_spans.last_mut() {
                // Bins come in column order: 0, 1, .., then the negative ones.
                let col = i as usize % fw;
                if pi >= 0 {
                    debug_assert_eq!(col, span.n_pos);
                    span.n_pos += 1;
                } else {
                    debug_assert_eq!(col, fw - (-pi) as usize);
                    span.n_neg += 1;
                }
            }
        }
        // Each row's negative bins must end at the last column (a run of signed bins).
        debug_assert!(row_spans.iter().zip(&rows).all(|(s, &r)| {
            s.n_neg == 0 || field_support[s.start + s.n_pos] as usize == r * fw + fw - s.n_neg
        }));
        let field = FieldGrid {
            width: fw,
            height: fh,
            fft: Fft2::new(fw, fh),
            rows,
            row_spans,
            upsample,
        };

        let sources = source_points(
            &grid,
            config.wavelength_um,
            config.condenser_na,
            config.source_points,
            pupil,
        );
        let (fw_px, fh_px) = (config.width_px, config.height_px);
        let vignette = vignette(fw_px, fh_px, config.vignetting);
        // The frame is centred on the optical axis (grid column width / 2).
        let frame = FrameWindow {
            width: fw_px,
            height: fh_px,
            x0: w / 2 - fw_px / 2,
            y0: h / 2 - fh_px / 2,
        };
        let fft = Fft2::new(w, h);
        Ok(Self {
            config,
            optics: Arc::new(Optics {
                grid,
                fft,
                support,
                support_key,
                key_kz,
                field,
                sources,
                vignette,
                frame,
            }),
        })
    }

    /// The configuration this camera was built from.
    pub fn config(&self) -> &CameraConfig {
        &self.config
    }

    /// Number of illumination source points (after merging coincident ones).
    pub fn source_count(&self) -> usize {
        self.optics.sources.len()
    }

    /// Sample-plane sampling, um per pixel.
    pub fn sample_um(&self) -> f64 {
        self.optics.grid.dx_um
    }
}

/// `1 - v (r / r_corner)^2` about the frame centre: the smooth fall-off of a slightly
/// misaligned or overfilled Köhler field (a stand-in, not a measured profile).
fn vignette(w: usize, h: usize, v: f64) -> Vec<f32> {
    let (cx, cy) = ((w as f64 - 1.0) / 2.0, (h as f64 - 1.0) / 2.0);
    let r2c = cx * cx + cy * cy;
    let mut out = Vec::with_capacity(w * h);
    for i in 0..h {
        for j in 0..w {
            let r2 = (j as f64 - cx).powi(2) + (i as f64 - cy).powi(2);
            out.push((1.0 - v * r2 / r2c.max(1.0)) as f32);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_pupil_support_is_a_disc_of_the_cutoff_radius() {
        let cam = Microscope::new(CameraConfig::oil_100x()).unwrap();
        let o = &cam.optics;
        // pi (NA / lambda / df)^2 = pi * 39.3^2 = 4856 bins.
        let n = o.support.len() as f64;
        assert!((n - 4856.0).abs() < 80.0, "{n}");
        // R = 39 bins: the fields go on a 160 x 160 grid (>= 4 R + 1 = 157).
        assert_eq!((o.field.width, o.field.height), (160, 160));
        let rows: Vec<usize> = (0..40).chain(121..160).collect();
        assert_eq!(o.field.rows, rows);
        let last = o.field.row_spans.last().unwrap();
        assert_eq!(last.start + last.n_pos + last.n_neg, o.support.len());
        // Row 0 of the disc: signed columns -39..=39.
        assert_eq!(
            (o.field.row_spans[0].n_pos, o.field.row_spans[0].n_neg),
            (40, 39)
        );
        assert!(o.field.upsample.is_some());
        let pip = Microscope::new(CameraConfig::air_4x()).unwrap();
        // 800 + 2 x 80 guard pixels = 960 = 2^6 3 5.
        assert_eq!((pip.optics.grid.width, pip.optics.field.width), (960, 960));
        assert_eq!(
            pip.optics.frame,
            FrameWindow {
                width: 800,
                height: 800,
                x0: 80,
                y0: 80
            }
        );
        assert_eq!(pip.optics.vignette.len(), 800 * 800);
        assert!(pip.optics.field.upsample.is_none());
        assert!(o.key_kz.len() < o.support.len() / 4);
        assert_eq!(cam.source_count(), 12);
    }

    #[test]
    fn fft_friendly_sizes() {
        assert_eq!(fft_friendly(157), 160);
        assert_eq!(fft_friendly(1229), 1250);
        assert_eq!(fft_friendly(7), 8);
    }

    #[test]
    fn a_too_coarse_pixel_for_the_na_is_an_error() {
        let mut c = CameraConfig::air_4x();
        c.na = 0.3; // 0.545 cycles/um > Nyquist 0.308
        c.immersion_index = 1.0;
        assert!(matches!(
            Microscope::new(c),
            Err(CameraError::PupilUndersampled { .. })
        ));
    }
}
