//! The autofocus benchmark (issue 7): every strategy from the same starts, and per
//! strategy the success rate, the distribution of frames and of the final error, and
//! how many frames the searches need per single-shot frame.
//!
//! Needs a camera that knows the true defocus (the simulated rig): that is the referee.

use serde::Serialize;
use zfocus_protocol::AxisSelect;

use super::{run, AutofocusError, Camera, DepthEstimator, FocusLockStage, FocuserConfig};
use super::{Outcome, Strategy};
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
    /// Runs that met the strategy's own stopping rule.
    pub converged: usize,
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
pub fn summarise(strategy: &'static str, runs: &[Outcome]) -> StrategySummary {
    let n = runs.len().max(1) as f64;
    let errors: Vec<f64> = runs
        .iter()
        .map(|o| o.final_defocus_um.map_or(f64::INFINITY, f64::abs))
        .collect();
    let frames: Vec<f64> = runs.iter().map(|o| o.frames as f64).collect();
    let successes = errors.iter().filter(|&&e| e <= SUCCESS_UM).count();
    StrategySummary {
        strategy,
        runs: runs.len(),
        successes,
        success_rate: successes as f64 / n,
        converged: runs.iter().filter(|o| o.converged).count(),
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
            let o = run(stage, camera, estimator, config, strategy)?;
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
}
