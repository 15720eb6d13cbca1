//! `zstack`: frames at evenly spaced positions over a range centred on the start, a
//! Gaussian (with an offset) fitted to their scores by least squares, and a move to its
//! peak (after Micro-Manager's Z-stack optimiser). Falls back to the best frame when the
//! fit has no peak inside the range.
//!
//! Its own rule (`converged`): the peak was bracketed, i.e. the fit's peak lies inside the
//! range and the best frame is not at either end. With a depth model the run is also
//! verified at the end ([`Focuser::finish`]); if the model cannot see where the pass ended,
//! the widening search brings the object back into its calibration and a second pass runs
//! there ([`Focuser::recentre_if_blind`]).

use serde_json::json;

use super::{positive, AutofocusError, Focuser, Outcome};
use crate::camera::Camera;
use crate::stage::Stage;

/// The strategy's name.
pub const NAME: &str = "zstack";

/// Options of `zstack`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ZStackOptions {
    /// Length of the range, centred on the start, um.
    pub range_um: f64,
    /// Spacing of the frames, um.
    pub step_um: f64,
}

impl Default for ZStackOptions {
    /// 10 um in 0.5 um steps: 21 frames.
    fn default() -> Self {
        ZStackOptions {
            range_um: 10.0,
            step_um: 0.5,
        }
    }
}

/// A fitted `offset + amplitude * exp(-(z - centre)^2 / (2 sigma^2))`.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct GaussianFit {
    /// Peak position, um.
    pub centre_um: f64,
    /// Width, um.
    pub sigma_um: f64,
    /// Height above the offset.
    pub amplitude: f64,
    /// Baseline.
    pub offset: f64,
    /// Root-mean-square residual.
    pub rms_residual: f64,
}

/// Least-squares Gaussian with an offset through `(z, y)`. For a given centre and width
/// the model is linear in amplitude and offset, solved exactly; centre and width are
/// found on a grid, then refined on finer grids around the best. `None` with fewer than
/// four points or no positive amplitude.
pub fn fit_gaussian(z: &[f64], y: &[f64]) -> Option<GaussianFit> {
    if z.len() != y.len() || z.len() < 4 {
        return None;
    }
    let (lo, hi) = z
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| {
            (a.min(v), b.max(v))
        });
    let span = hi - lo;
    if span.is_nan() || span <= 0.0 {
        return None;
    }
    let spacing = span / (z.len() - 1) as f64;
    let solve = |c: f64, s: f64| -> Option<GaussianFit> {
        // Normal equations of y = a g + b.
        let (mut sg, mut sgg, mut sy, mut sgy) = (0.0, 0.0, 0.0, 0.0);
        let n = z.len() as f64;
        for (&zi, &yi) in z.iter().zip(y) {
            let g = (-(zi - c).powi(2) / (2.0 * s * s)).exp();
            sg += g;
            sgg += g * g;
            sy += yi;
            sgy += g * yi;
        }
        let det = n * sgg - sg * sg;
        if det.abs() < 1e-12 {
            return None;
        }
        let a = (n * sgy - sg * sy) / det;
        let b = (sy - a * sg) / n;
        let rss: f64 = z
            .iter()
            .zip(y)
            .map(|(&zi, &yi)| {
                let r = yi - (a * (-(zi - c).powi(2) / (2.0 * s * s)).exp() + b);
                r * r
            })
            .sum();
        Some(GaussianFit {
            centre_um: c,
            sigma_um: s,
            amplitude: a,
            offset: b,
            rms_residual: (rss / n).sqrt(),
        })
    };
    let mut best: Option<GaussianFit> = None;
    let consider = |best: &mut Option<GaussianFit>, c: f64, s: f64| {
        if let Some(f) = solve(c, s) {
            if f.amplitude > 0.0 && best.is_none_or(|b| f.rms_residual < b.rms_residual) {
                *best = Some(f);
            }
        }
    };
    // Widths from half a step to the whole span, centres over the range.
    let (s_lo, s_hi) = ((0.5 * spacing).max(1e-6), span);
    for i in 0..=40 {
        let c = lo + span * f64::from(i) / 40.0;
        for j in 0..=24 {
            let s = s_lo * (s_hi / s_lo).powf(f64::from(j) / 24.0);
            consider(&mut best, c, s);
        }
    }
    // Refine: three rounds of a 21 x 21 grid, each a tenth of the last's extent.
    let (mut dc, mut ds) = (span / 40.0, (s_hi / s_lo).powf(1.0 / 24.0));
    for _ in 0..3 {
        let b = best?;
        for i in -10..=10 {
            let c = b.centre_um + dc * f64::from(i) / 10.0;
            for j in -10..=10 {
                let s = b.sigma_um * ds.powf(f64::from(j) / 10.0);
                consider(&mut best, c, s);
            }
        }
        dc /= 10.0;
        ds = ds.powf(0.1);
    }
    best
}

/// One pass: the stack around the present position, the fit, the move. Whether the peak
/// was bracketed (the fit's peak inside the range and the best frame not at its ends: a
/// peak at an end may lie beyond it), and the pass's figures.
fn pass<S: Stage + ?Sized, C: Camera + ?Sized>(
    f: &mut Focuser<'_, S, C>,
    range: f64,
    step: f64,
    n: usize,
) -> Result<(bool, serde_json::Value), AutofocusError> {
    let z0 = f.position_um();
    let lo = z0 - range / 2.0;
    let hi = z0 + range / 2.0;
    f.check_span(&format!("zstack over {range} um"), lo, hi)?;
    let mut zs = Vec::with_capacity(n);
    let mut ys = Vec::with_capacity(n);
    for i in 0..n {
        let z = lo + (hi - lo) * i as f64 / (n - 1) as f64;
        ys.push(f.score_at(z)?);
        zs.push(z);
    }
    let fit = fit_gaussian(&zs, &ys);
    let best = ys
        .iter()
        .enumerate()
        .fold(0, |bi, (i, &y)| if y > ys[bi] { i } else { bi });
    let best_frame = zs[best];
    let peak = fit.map(|g| g.centre_um).filter(|c| (lo..=hi).contains(c));
    f.move_to(peak.unwrap_or(best_frame))?;
    let bracketed = peak.is_some() && best > 0 && best + 1 < n;
    Ok((
        bracketed,
        json!({"fit": fit, "best_frame_um": best_frame, "bracketed": bracketed,
               "range_um": range, "step_um": step}),
    ))
}

/// Runs `zstack` from the present position: one pass; if the depth model cannot see where
/// it ended, the widening search and a second pass from where the model sees again.
pub fn run<S: Stage + ?Sized, C: Camera + ?Sized>(
    f: Focuser<'_, S, C>,
    o: &ZStackOptions,
) -> Result<Outcome, AutofocusError> {
    let range = positive("zstack range_um", o.range_um)?;
    let step = positive("zstack step_um", o.step_um)?;
    let n = (range / step).round() as usize + 1;
    if !(2..=10_000).contains(&n) {
        return Err(AutofocusError::BadOption {
            name: "zstack range_um / step_um",
            value: range / step,
            need: "between 1 and 10000 (frames - 1)",
        });
    }
    f.run_passes(NAME, |f| pass(f, range, step, n))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_fit_finds_a_noiseless_gaussian() {
        let z: Vec<f64> = (0..21).map(|i| 45.0 + 0.5 * f64::from(i)).collect();
        let y: Vec<f64> = z
            .iter()
            .map(|&z| 3.0 + 10.0 * (-(z - 50.3f64).powi(2) / (2.0 * 0.8f64.powi(2))).exp())
            .collect();
        let g = fit_gaussian(&z, &y).expect("a fit");
        assert!((g.centre_um - 50.3).abs() < 1e-3, "{g:?}");
        assert!((g.sigma_um - 0.8).abs() < 1e-3, "{g:?}");
        assert!((g.amplitude - 10.0).abs() < 1e-2, "{g:?}");
        assert!((g.offset - 3.0).abs() < 1e-2, "{g:?}");
    }

    #[test]
    fn the_fit_refuses_too_few_points_and_flat_data() {
        assert!(fit_gaussian(&[1.0, 2.0, 3.0], &[1.0, 2.0, 1.0]).is_none());
        assert!(fit_gaussian(&[1.0, 1.0, 1.0, 1.0], &[1.0, 2.0, 1.0, 0.0]).is_none());
    }
}
