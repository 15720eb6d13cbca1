//! Köhler illumination as a few mutually incoherent source points.
//!
//! Owns where the source points sit and what they weigh; knows nothing about objects.
//!
//! In Köhler illumination every point of the condenser aperture becomes one plane wave
//! at the sample, tilted by the point's position, and different points are mutually
//! incoherent; the image is the intensity-weighted sum of the images each plane wave
//! forms (Abbe's method of source integration; Born & Wolf, *Principles of Optics*,
//! chapter 10, and Goodman, *Statistical Optics*, chapter 7). The uniformly filled
//! condenser disc of radius `R = NA_c / lambda` (spatial frequency) is sampled by `N`
//! points of equal weight `1 / N` on Vogel's sunflower spiral (*Math. Biosci.* 44, 179
//! (1979)): point `k` at radius `R sqrt((k + 1/2) / N)` and angle `k * 137.5 deg`, each
//! standing for an almost equal-area cell of the disc. A single ring (`1 + 4` or `1 + 6`
//! points) leaves gaps of ~0.7 R: at a defocus `d` the images of neighbouring points
//! are shifted by `d lambda Delta f / n`, so beyond a few depths of field a sparse source
//! prints several displaced copies of every edge, which inflates every gradient-based
//! focus measure there (found with the pipette: with 1 + 4 points its tip window was
//! "sharpest" 130 um out of focus; from about 11 points on it is sharpest at focus). The
//! spiral's points are spread evenly, so a dozen suffice. `N = 1` is the centre point
//! (coherent illumination). Points are snapped to the grid's frequency bins, so every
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

/// `count` source points filling the condenser NA, each kept inside the objective pupil
/// `pupil_cycles_per_um`.
pub(crate) fn source_points(
    grid: &Grid,
    wavelength_um: f64,
    condenser_na: f64,
    count: usize,
    pupil_cycles_per_um: f64,
) -> Vec<SourcePoint> {
    let dfx = 1.0 / (grid.width as f64 * grid.dx_um);
    let dfy = 1.0 / (grid.height as f64 * grid.dx_um);
    let big_r = condenser_na / wavelength_um;
    let count = count.max(1);
    let weight = 1.0 / count as f32;
    let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
    let mut points: Vec<SourcePoint> = Vec::with_capacity(count);
    for k in 0..count {
        let (radius, angle) = if count == 1 {
            (0.0, 0.0)
        } else {
            (
                big_r * ((k as f64 + 0.5) / count as f64).sqrt(),
                k as f64 * golden,
            )
        };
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
    fn sunflower_points_fill_the_disc_and_weigh_one_in_total() {
        let pts = source_points(&grid(), 0.55, 0.5, 12, 1.3 / 0.55);
        assert_eq!(pts.len(), 12);
        let total: f32 = pts.iter().map(|s| s.weight).sum();
        assert!((total - 1.0).abs() < 1e-6);
        // R = 0.5 / 0.55 cycles/um = 15.1 bins of 1 / 16.64 um; the outermost point sits
        // at R sqrt(11.5 / 12) = 14.8 bins.
        let r = |s: &SourcePoint| ((s.p * s.p + s.q * s.q) as f64).sqrt();
        let max = pts.iter().map(r).fold(0.0, f64::max);
        assert!((max - 14.8).abs() < 0.8, "{max}");
        let min = pts.iter().map(r).fold(f64::INFINITY, f64::min);
        assert!(min < 4.0 + 1.0, "{min}"); // R sqrt(0.5 / 12) = 3.1 bins
    }

    #[test]
    fn a_zero_condenser_na_is_one_coherent_point() {
        let pts = source_points(&grid(), 0.55, 0.0, 7, 1.3 / 0.55);
        assert_eq!(
            pts,
            vec![SourcePoint {
                p: 0,
                q: 0,
                weight: 1.0
            }]
        );
    }
}
