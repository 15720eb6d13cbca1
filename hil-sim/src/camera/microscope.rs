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

/// A validated camera, cheap to clone.
#[derive(Clone)]
pub struct Camera {
    pub(crate) config: CameraConfig,
    pub(crate) optics: Arc<Optics>,
}

impl std::fmt::Debug for Camera {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Camera")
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
    /// Half-open row ranges of the spectrum that hold support bins.
    pub(crate) row_runs: Vec<(usize, usize)>,
    pub(crate) sources: Vec<SourcePoint>,
    /// Illumination non-uniformity, row-major, 1 at the centre.
    pub(crate) vignette: Vec<f32>,
}

impl Camera {
    /// Validates `config` and builds the tables.
    pub fn new(config: CameraConfig) -> Result<Self, CameraError> {
        config.validate()?;
        let dx = config.sample_um();
        let grid = Grid {
            width: config.width_px,
            height: config.height_px,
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
        let mut rows_used = vec![false; h];
        for (q, used) in rows_used.iter_mut().enumerate() {
            let fy = grid.fy(q);
            for p in 0..w {
                let fx = grid.fx(p);
                if fx * fx + fy * fy <= pupil * pupil {
                    let (pi, qi) = (Grid::signed_bin(p, w), Grid::signed_bin(q, h));
                    let key = (pi * pi) as u64 * (h * h) as u64 + (qi * qi) as u64 * (w * w) as u64;
                    entries.push((key, (q * w + p) as u32));
                    *used = true;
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
        let mut row_runs = Vec::new();
        let mut start = None;
        for (q, &used) in rows_used.iter().chain([false].iter()).enumerate() {
            match (used, start) {
                (true, None) => start = Some(q),
                (false, Some(s)) => {
                    row_runs.push((s, q));
                    start = None;
                }
                _ => {}
            }
        }

        let sources = source_points(
            &grid,
            config.wavelength_um,
            config.condenser_na,
            config.source_ring_points,
            pupil,
        );
        let vignette = vignette(w, h, config.vignetting);
        let fft = Fft2::new(w, h);
        Ok(Self {
            config,
            optics: Arc::new(Optics {
                grid,
                fft,
                support,
                support_key,
                key_kz,
                row_runs,
                sources,
                vignette,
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
        let cam = Camera::new(CameraConfig::oil_100x()).unwrap();
        let o = &cam.optics;
        // pi (NA / lambda / df)^2 = pi * 39.3^2 = 4856 bins.
        let n = o.support.len() as f64;
        assert!((n - 4856.0).abs() < 80.0, "{n}");
        assert_eq!(o.row_runs.len(), 2);
        assert_eq!(o.row_runs[0].0, 0);
        assert_eq!(o.row_runs[1].1, 256);
        assert!(o.key_kz.len() < o.support.len() / 4);
        assert_eq!(cam.source_count(), 7);
    }

    #[test]
    fn a_too_coarse_pixel_for_the_na_is_an_error() {
        let mut c = CameraConfig::air_4x();
        c.na = 0.3; // 0.545 cycles/um > Nyquist 0.308
        c.immersion_index = 1.0;
        assert!(matches!(
            Camera::new(c),
            Err(CameraError::PupilUndersampled { .. })
        ));
    }
}
