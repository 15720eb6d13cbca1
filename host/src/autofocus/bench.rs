//! The autofocus benchmark (issue 7): every strategy from the same starts, and per
//! strategy the success rate, the distribution of frames and of the final error, and
//! how many frames the searches need per single-shot frame.
//!
//! Needs a camera that knows the true defocus (the simulated rig): that is the referee.

use serde::Serialize;
use zfocus_protocol::AxisSelect;

use super::{run, AutofocusError, DepthEstimator, FocusLockStage, FocuserConfig};
use super::{Outcome, Strategy};
use crate::camera::Camera;
use crate::stage::Stage;

/// A run succeeds when it ends within this true |defocus|, um (issue 7).
pub const SUCCESS_UM: f64 = 0.1;

/// Figures of one strategy over the runs.
#[derive(Debug, Clone, Serialize)]
pub struct StrategySummary {
    /// The strategy.
    pub strategy: &'static str,
    /// Runs.
    pub runs: usize,
    /// Runs ending within [`SUCCESS_UM`].
    pub successes: usize,
    /// `successes / runs`.
    pub success_rate: f64,
    /// Runs that reported success ([`Outcome::converged`]).
    pub converged: usize,
    /// Runs that reported success but ended beyond [`SUCCESS_UM`] (must be 0: a claim of
    /// focus the rig did not have).
    pub false_successes: usize,
    /// Runs that said they could not see focus ([`Outcome::blind`]).
    pub blind: usize,
    /// The capture range: the widest interval of starts around 0 um from which every run
    /// succeeded, `[lo, hi]` um (bounded by the starts tried; `None` if the start
    /// nearest 0 failed).
    pub capture_range_um: Option<[f64; 2]>,
    /// Median frames per run.
    pub frames_median: f64,
    /// Mean frames per run.
    pub frames_mean: f64,
    /// Most frames of a run.
    pub frames_max: usize,
    /// Median final |defocus|, um.
    pub error_median_um: f64,
    /// 90th percentile of the final |defocus|, um.
    pub error_p90_um: f64,
    /// Largest final |defocus|, um.
    pub error_max_um: f64,
    /// Mean travel per run, um.
    pub travel_mean_um: f64,
    /// Mean run time on the controller's clock, s.
    pub elapsed_mean_s: f64,
    /// Mean host wall time per run, s.
    pub wall_mean_s: f64,
    /// Mean frames divided by single-shot's mean frames (when single-shot ran).
    pub frames_vs_single_shot: Option<f64>,
}

/// The benchmark's result.
#[derive(Debug, Clone, Serialize)]
pub struct BenchReport {
    /// The starting defocus of each run, um.
    pub starts_um: Vec<f64>,
    /// One summary per strategy, in the order run.
    pub strategies: Vec<StrategySummary>,
}

/// The `q` quantile (0..=1) of `v` by linear interpolation; NaN if empty.
pub fn quantile(v: &[f64], q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let pos = q.clamp(0.0, 1.0) * (s.len() - 1) as f64;
    let (i, frac) = (pos.floor() as usize, pos.fract());
    if i + 1 < s.len() {
        s[i] + frac * (s[i + 1] - s[i])
    } else {
        s[i]
    }
}

/// Summarises the runs of one strategy.
/// The widest interval around 0 of `starts` whose runs all succeeded (`ok`), as
/// `[lo, hi]`; `None` if the start nearest 0 failed.
pub fn capture_range(starts_um: &[f64], ok: &[bool]) -> Option<[f64; 2]> {
    let side = |sign: f64| {
        let mut v: Vec<(f64, bool)> = starts_um
            .iter()
            .zip(ok)
            .filter(|(&d, _)| d * sign >= 0.0)
            .map(|(&d, &k)| (d.abs(), k))
            .collect();
        v.sort_by(|a, b| a.0.total_cmp(&b.0));
        let mut reach = None;
        for (d, k) in v {
            if !k {
                break;
            }
            reach = Some(d);
        }
        reach
    };
    let nearest_ok = starts_um
        .iter()
        .zip(ok)
        .min_by(|a, b| a.0.abs().total_cmp(&b.0.abs()))
        .is_some_and(|(_, &k)| k);
    nearest_ok.then(|| [-side(-1.0).unwrap_or(0.0), side(1.0).unwrap_or(0.0)])
}

/// Summarises the runs of one strategy.
pub fn summarise(strategy: &'static str, runs: &[Outcome]) -> StrategySummary {
    let n = runs.len().max(1) as f64;
    let errors: Vec<f64> = runs
        .iter()
        .map(|o| o.final_defocus_um.map_or(f64::INFINITY, f64::abs))
        .collect();
    let frames: Vec<f64> = runs.iter().map(|o| o.frames as f64).collect();
    let successes = errors.iter().filter(|&&e| e <= SUCCESS_UM).count();
    let starts: Vec<f64> = runs
        .iter()
        .map(|o| o.start_defocus_um.unwrap_or(f64::NAN))
        .collect();
    let ok: Vec<bool> = errors.iter().map(|&e| e <= SUCCESS_UM).collect();
    StrategySummary {
        strategy,
        runs: runs.len(),
        successes,
        success_rate: successes as f64 / n,
        converged: runs.iter().filter(|o| o.converged).count(),
        false_successes: runs
            .iter()
            .zip(&errors)
            .filter(|(o, &e)| o.converged && e > SUCCESS_UM)
            .count(),
        blind: runs.iter().filter(|o| o.blind.is_some()).count(),
        capture_range_um: capture_range(&starts, &ok),
        frames_median: quantile(&frames, 0.5),
        frames_mean: frames.iter().sum::<f64>() / n,
        frames_max: runs.iter().map(|o| o.frames).max().unwrap_or(0),
        error_median_um: quantile(&errors, 0.5),
        error_p90_um: quantile(&errors, 0.9),
        error_max_um: errors.iter().copied().fold(0.0, f64::max),
        travel_mean_um: runs.iter().map(|o| o.travel_um).sum::<f64>() / n,
        elapsed_mean_s: runs.iter().map(|o| o.elapsed_s).sum::<f64>() / n,
        wall_mean_s: runs.iter().map(|o| o.wall_s).sum::<f64>() / n,
        frames_vs_single_shot: None,
    }
}

/// Runs every strategy from every start: the axis is first moved to `focus_um + start`
/// (not counted), then the strategy runs. `focus_um` is where the object is in focus.
#[allow(clippy::too_many_arguments)]
pub fn bench<S, C>(
    stage: &mut S,
    camera: &mut C,
    estimator: Option<&DepthEstimator>,
    config: FocuserConfig,
    focus_um: f64,
    starts_um: &[f64],
    strategies: &[Strategy],
    mut progress: impl FnMut(&Strategy, usize, &Outcome),
) -> Result<BenchReport, AutofocusError>
where
    S: Stage + FocusLockStage + ?Sized,
    C: Camera + ?Sized,
{
    let mut summaries = Vec::with_capacity(strategies.len());
    for strategy in strategies {
        let mut outcomes = Vec::with_capacity(starts_um.len());
        for (i, &d0) in starts_um.iter().enumerate() {
            stage.move_to(config.axis, focus_um + d0)?;
            stage.wait_settled(AxisSelect::One(config.axis), 5.0)?;
            let mut o = run(stage, camera, estimator, config, strategy)?;
            o.start_defocus_um = Some(d0);
            progress(strategy, i, &o);
            outcomes.push(o);
        }
        summaries.push(summarise(strategy.name(), &outcomes));
    }
    let single = summaries
        .iter()
        .find(|s| s.strategy == super::single_shot::NAME)
        .map(|s| s.frames_mean);
    if let Some(single) = single.filter(|&f| f > 0.0) {
        for s in &mut summaries {
            s.frames_vs_single_shot = Some(s.frames_mean / single);
        }
    }
    Ok(BenchReport {
        starts_um: starts_um.to_vec(),
        strategies: summaries,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_interpolate() {
        let v = [4.0, 1.0, 3.0, 2.0];
        assert_eq!(quantile(&v, 0.5), 2.5);
        assert_eq!(quantile(&v, 0.0), 1.0);
        assert_eq!(quantile(&v, 1.0), 4.0);
        assert!((quantile(&v, 0.9) - 3.7).abs() < 1e-12);
        assert!(quantile(&[], 0.5).is_nan());
    }

    #[test]
    fn the_capture_range_stops_at_the_first_failure_on_each_side() {
        let starts = [0.5, -1.0, 2.0, -3.0, 4.0, 6.0, -0.2];
        let ok = [true, true, true, false, false, true, true];
        assert_eq!(capture_range(&starts, &ok), Some([-1.0, 2.0]));
        // A failure nearest focus: no capture range at all.
        assert_eq!(capture_range(&[0.1, 1.0], &[false, true]), None);
        assert_eq!(capture_range(&[0.1, 1.0], &[true, true]), Some([0.0, 1.0]));
    }
}
