//! The GPR depth model for `single-shot` and `lock`, calibrated on the rig it will
//! focus: a sweep of the axis through the [`Stage`] trait around the position where
//! the object is in focus, one [`Camera`] frame per step, labelled with the commanded
//! offset from that position (paper 1's calibration sweep).
//!
//! The model uses all nine focus measures (issue 16): on the platforms they halve to
//! quarter the cross-validated error of paper 1's four (platform-a 0.0095 against
//! 0.025 um, platform-b 0.0019 against 0.079 um over +-3 um, with the noise floor chosen
//! by the data) and, more to the point for a loop, they know their limits: on a sweep of
//! -15..15 um every frame beyond the calibrated +-3 um falls outside the model's
//! calibration ([`crate::depth::CalibrationRange`]), where the four-feature model passes
//! some frames just beyond the edge with estimates up to 1 um short.

use crate::calibrate::{
    calibrate, measure_names, sweep, CalibrateOptions, FeatureExtractor, Region, SweepPlan,
};
use crate::depth::{DepthModel, FeatureChoice, FitOptions};
use crate::stage::Stage;
use zfocus_protocol::Axis;

use super::AutofocusError;
use crate::camera::Camera;

/// How to sweep.
#[derive(Debug, Clone, PartialEq)]
pub struct SweepOptions {
    /// The axis position at which the object is in focus, um.
    pub focus_um: f64,
    /// The sweep covers `focus_um +- half_range_um`, um.
    pub half_range_um: f64,
    /// Step, um.
    pub step_um: f64,
    /// Scene name, recorded in the model.
    pub scene: Option<String>,
}

/// Sweeps `axis` over `focus_um +- half_range_um` ([`crate::calibrate::sweep`], each
/// frame labelled with its commanded offset) and fits a GPR model of defocus on all nine
/// focus measures, without cross-validation; leaves the axis back at `focus_um`.
pub fn calibrate_sweep<S: Stage + ?Sized, C: Camera + ?Sized>(
    stage: &mut S,
    camera: &mut C,
    axis: Axis,
    o: &SweepOptions,
) -> Result<DepthModel, AutofocusError> {
    let half = super::positive("sweep half_range_um", o.half_range_um)?;
    let step = super::positive("sweep step_um", o.step_um)?;
    let plan = SweepPlan::symmetric(axis, o.focus_um, half, step)?;
    let swept = sweep(stage, camera, &plan, |_| ())?;
    let mut ex = FeatureExtractor::new(Region::Whole, true);
    let mut rows = Vec::with_capacity(swept.frames.len());
    let mut size = [0, 0];
    for frame in &swept.frames {
        size = ex.measured_size(frame.width_px, frame.height_px);
        rows.push(ex.measure(frame)?.values);
    }
    let opts = CalibrateOptions {
        features: FeatureChoice::All,
        folds: 0,
        fit: FitOptions::default(),
        scene: o.scene.clone(),
        ..CalibrateOptions::default()
    };
    Ok(calibrate(&measure_names(), &rows, &swept.z_um, size, &opts)?.model)
}
