//! The servo from many starts ([`bench`]), where each start is placed from above
//! ([`place`]), and the calibration of the tip region's focus offset
//! ([`calibrate_roi_offset`]) on the rig.

use serde::Serialize;
use zfocus_protocol::AxisSelect;

use crate::camera::Camera;
use crate::stage::Stage;

use super::classifier::{check_classifier, DepthClassifier};
use super::{fine_search, servo, ServoError, ServoOptions, ServoOutcome, AXIS};

/// Heights above focus, um, from which [`calibrate_roi_offset`] runs the fine search.
pub const CALIBRATION_STARTS_UM: [f64; 5] = [4.0, 9.0, 14.0, 19.0, 24.0];

/// Measures [`ServoOptions::roi_peak_offset_um`] by the servo's own fine search: from
/// each height `focus_um + CALIBRATION_STARTS_UM[i]` (the approach margin and the
/// coarse phase's typical error about it), three frames and their Gaussian peak; the
/// offset is the mean of `peak - focus_um`. Measuring with the same three-point search
/// the servo uses also takes out the bias of fitting a Gaussian to a curve that is not
/// quite one. `focus_um` is where the tip is in focus: on hardware, found by eye once
/// per pipette and objective; on the simulated rig, known. 15 frames.
pub fn calibrate_roi_offset<S, C>(
    stage: &mut S,
    camera: &mut C,
    focus_um: f64,
    options: &ServoOptions,
) -> Result<f64, ServoError>
where
    S: Stage + ?Sized,
    C: Camera + ?Sized,
{
    let mut peaks = Vec::new();
    for d in CALIBRATION_STARTS_UM {
        place(stage, focus_um + d, options)?;
        match fine_search(stage, camera, options)? {
            Ok(z) if z.is_finite() => peaks.push(z - focus_um),
            Ok(_) => {
                return Err(ServoError::Setup(
                    "the tip region could not be scored".into(),
                ))
            }
            Err(stop) => return Err(ServoError::Setup(stop.to_string())),
        }
    }
    Ok(peaks.iter().sum::<f64>() / peaks.len() as f64)
}

/// A run succeeds when the tip ends within this true |defocus|, um (issue 7: a tenth of
/// the 4x objective's 55 um depth of field).
pub const SUCCESS_UM: f64 = 5.0;

/// Figures over servo runs from many starts.
#[derive(Debug, Clone, Serialize)]
pub struct ServoBench {
    /// Starting tip defocus of each run, um.
    pub starts_um: Vec<f64>,
    /// Runs.
    pub runs: usize,
    /// Runs ending within [`SUCCESS_UM`] of focus.
    pub successes: usize,
    /// `successes / runs`.
    pub success_rate: f64,
    /// Runs that ended within [`SUCCESS_UM`] in at most 5 frames.
    pub within_5_frames: usize,
    /// Runs stopped for safety, and why.
    pub stops: Vec<String>,
    /// Median and largest frames per run.
    pub frames_median: f64,
    /// Largest frames of a run.
    pub frames_max: usize,
    /// Median, 90th percentile and largest final |defocus|, um.
    pub error_median_um: f64,
    /// 90th percentile, um.
    pub error_p90_um: f64,
    /// Largest, um.
    pub error_max_um: f64,
    /// The lowest position any run commanded, relative to the floor, um (>= 0: never
    /// below it).
    pub lowest_above_floor_um: f64,
    /// Median time of a run on the stage's clock, s (a slow serial link shows here).
    pub time_median_s: f64,
    /// Longest run on the stage's clock, s.
    pub time_max_s: f64,
    /// Every run.
    pub outcomes: Vec<ServoOutcome>,
}

/// Runs [`servo`] once from each start (tip defocus `starts_um[i]`, placed with the
/// manipulator at `focus_um + start` before the run, from above) and summarises.
/// Needs a camera that knows the true defocus (the simulated rig).
pub fn bench<S, C, K>(
    stage: &mut S,
    camera: &mut C,
    classifier: &mut K,
    focus_um: f64,
    starts_um: &[f64],
    options: &ServoOptions,
    mut progress: impl FnMut(usize, &ServoOutcome),
) -> Result<ServoBench, ServoError>
where
    S: Stage + ?Sized,
    C: Camera + ?Sized,
    K: DepthClassifier + ?Sized,
{
    check_classifier(camera, classifier)?;
    let mut outcomes = Vec::with_capacity(starts_um.len());
    for (i, &d0) in starts_um.iter().enumerate() {
        place(stage, focus_um + d0, options)?;
        let o = servo(stage, camera, classifier, options)?;
        progress(i, &o);
        outcomes.push(o);
    }
    let errors: Vec<f64> = outcomes
        .iter()
        .map(|o| o.final_defocus_um.map_or(f64::INFINITY, f64::abs))
        .collect();
    let frames: Vec<f64> = outcomes.iter().map(|o| o.frames as f64).collect();
    let times: Vec<f64> = outcomes.iter().map(|o| o.elapsed_s).collect();
    let ok = |o: &ServoOutcome| o.final_defocus_um.is_some_and(|d| d.abs() <= SUCCESS_UM);
    let successes = outcomes.iter().filter(|o| ok(o)).count();
    let q = crate::autofocus::bench::quantile;
    Ok(ServoBench {
        starts_um: starts_um.to_vec(),
        runs: outcomes.len(),
        successes,
        success_rate: successes as f64 / outcomes.len().max(1) as f64,
        within_5_frames: outcomes.iter().filter(|o| ok(o) && o.frames <= 5).count(),
        stops: outcomes
            .iter()
            .filter_map(|o| o.stopped.as_ref().map(ToString::to_string))
            .collect(),
        frames_median: q(&frames, 0.5),
        frames_max: outcomes.iter().map(|o| o.frames).max().unwrap_or(0),
        error_median_um: q(&errors, 0.5),
        error_p90_um: q(&errors, 0.9),
        error_max_um: errors.iter().copied().fold(0.0, f64::max),
        lowest_above_floor_um: outcomes
            .iter()
            .map(|o| o.lowest_um - o.floor_um)
            .fold(f64::INFINITY, f64::min),
        time_median_s: q(&times, 0.5),
        time_max_s: times.iter().copied().fold(0.0, f64::max),
        outcomes,
    })
}

/// Puts the manipulator at `z_um` (refused below the floor), at the speeds of `options`.
pub fn place<S: Stage + ?Sized>(
    stage: &mut S,
    z_um: f64,
    options: &ServoOptions,
) -> Result<(), ServoError> {
    if !(z_um.is_finite() && z_um >= options.floor_um) {
        return Err(ServoError::Setup(format!(
            "the start at {z_um:.2} um is below the floor at {:.2} um",
            options.floor_um
        )));
    }
    let status = stage.status()?;
    let from = status.axis(AXIS).map_or(z_um, |a| a.target_um);
    let speed = if z_um.min(from) - options.floor_um <= options.slow_zone_um {
        options.slow_speed_um_per_s
    } else {
        options.speed_um_per_s
    };
    stage.set_speed(AXIS, speed)?;
    stage.move_to(AXIS, z_um)?;
    stage.wait_settled(
        AxisSelect::One(AXIS),
        2.0 + 1.5 * (z_um - from).abs() / speed,
    )?;
    Ok(())
}
