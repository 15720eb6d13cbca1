//! Köhler illumination as a few mutually incoherent source points.
//!
//! Owns where the source points sit and what they weigh; knows nothing about objects.
//!
//! In Köhler illumination every point of the condenser aperture becomes one plane wave
//! at the sample, tilted by the point's position, and different points are mutually
//! incoherent; the image is the intensity-weighted sum of the images each plane wave
//! forms (Abbe's method of source integration; Born & Wolf, *Principles of Optics*,
//! chapter 10, and Goodman, *Statistical Optics*, chapter 7). Here the
//! uniformly filled condenser disc of radius `NA_c / lambda` (spatial frequency) is cut
//! into `1 + m` cells of equal area: a central disc of radius `R / sqrt(1 + m)` and `m`
//! equal sectors of the remaining annulus. Each cell is represented by one point of
//! weight `1 / (1 + m)`: the centre, and for the sectors the point at the annulus' RMS
//! radius `R sqrt((m + 2) / (2 (m + 1)))` (0.756 R for m = 6, 0.775 R for m = 4) in the
//! middle of the sector. Points are snapped to the grid's frequency bins, so every
//! tilted wave is periodic on the grid; points that snap to the same bin are merged.

use super::propagation::Grid;

/// One plane wave of the illumination: frequency bins and weight.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct SourcePoint {
    /// Column frequency bin (signed): `fx = p / (width dx)`.
    pub(crate) p: i64,
    /// Row frequency bin (signed).
    pub(crate) q: i64,
    /// Fraction of the illumination this point carries; all weights sum to 1.
    pub(crate) weight: f32,
}

/// The source points for a condenser NA and `ring` points on the ring, each kept inside
/// the objective pupil `pupil_cycles_per_um`.
pub(crate) fn source_points(
    grid: &Grid,
    wavelength_um: f64,
    condenser_na: f64,
    ring: usize,
    pupil_cycles_per_um: f64,
) -> Vec<SourcePoint> {
    let dfx = 1.0 / (grid.width as f64 * grid.dx_um);
    let dfy = 1.0 / (grid.height as f64 * grid.dx_um);
    let big_r = condenser_na / wavelength_um;
    let m = ring as f64;
    let radius = big_r * ((m + 2.0) / (2.0 * (m + 1.0))).sqrt();
    let weight = 1.0 / (ring as f32 + 1.0);
    let mut points: Vec<SourcePoint> = vec![SourcePoint {
        p: 0,
        q: 0,
        weight,
    }];
    for k in 0..ring {
        let angle = 2.0 * std::f64::consts::PI * k as f64 / m;
        let mut p = (radius * angle.cos() / dfx).round() as i64;
        let mut q = (radius * angle.sin() / dfy).round() as i64;
        // Rounding may push a point just outside the pupil: pull it back in.
        while ((p as f64 * dfx).powi(2) + (q as f64 * dfy).powi(2)).sqrt() > pupil_cycles_per_um {
            if p.abs() >= q.abs() {
                p -= p.signum();
            } else {
                q -= q.signum();
            }
        }
        match points.iter_mut().find(|s| s.p == p && s.q == q) {
            Some(existing) => existing.weight += weight,
            None => points.push(SourcePoint { p, q, weight }),
        }
    }
    points
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid() -> Grid {
        Grid {
            width: 256,
            height: 256,
            dx_um: 0.065,
            n_over_lambda: 1.33 / 0.55,
            k0: 2.0 * std::f64::consts::PI / 0.55,
            medium_index: 1.33,
        }
    }

    #[test]
    fn one_plus_six_points_weigh_one_in_total() {
        let pts = source_points(&grid(), 0.55, 0.5, 6, 1.3 / 0.55);
        assert_eq!(pts.len(), 7);
        let total: f32 = pts.iter().map(|s| s.weight).sum();
        assert!((total - 1.0).abs() < 1e-6);
        // Ring radius 0.756 * 0.5 / 0.55 = 0.687 cycles/um = 11.4 bins of 1 / 16.64 um.
        assert_eq!((pts[1].p, pts[1].q), (11, 0));
    }

    #[test]
    fn a_zero_condenser_na_is_one_coherent_point() {
        let pts = source_points(&grid(), 0.55, 0.0, 4, 1.3 / 0.55);
        assert_eq!(pts, vec![SourcePoint { p: 0, q: 0, weight: 1.0 }]);
    }
}
