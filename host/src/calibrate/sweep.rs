//! The calibration sweep (paper 1's "Gaussian Process Regression" section: frames of the
//! object at known depths around focus): ONE loop over any [`Stage`] and any [`Camera`],
//! used by `zfocus calibrate` (a simulated rig or a controller on a port), by `track`'s
//! calibration and by the autofocus strategies that calibrate on the rig they focus.
//!
//! Each step moves the axis to `centre + offset`, waits until it has settled (on the
//! stage's own clock: wall time on hardware, simulated time on a stepped rig) and takes
//! one frame. What a frame is labelled with is the caller's choice ([`Label`]): the
//! commanded offset, where the controller says the axis settled, or the camera's ground
//! truth (a simulated camera knows the true defocus). The sweep owns no fit: its frames
//! and labels go to [`super::calibrate`] with whatever cross-validation the caller asks.

use zfocus_protocol::{Axis, AxisSelect};

use crate::camera::{Camera, CaptureError};
use crate::frames::Frame;
use crate::stage::{Stage, StageError};

/// What each frame's depth label is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Label {
    /// The commanded offset from the centre (what an open-loop sweep knows).
    Commanded,
    /// Where the controller reported the axis once it had settled, less the centre.
    Settled,
    /// The frame's ground-truth defocus (a simulated camera's); an error on a camera
    /// that has none.
    Truth,
}

/// One sweep.
#[derive(Debug, Clone, PartialEq)]
pub struct SweepPlan {
    /// The axis moved.
    pub axis: Axis,
    /// The axis position the offsets are from (where the object is in focus), um.
    pub centre_um: f64,
    /// The offsets visited, in order, um.
    pub offsets_um: Vec<f64>,
    /// Longest wait for each move to settle, s (the stage's clock).
    pub settle_timeout_s: f64,
    /// What the frames are labelled with.
    pub label: Label,
    /// Whether to move back to the centre (and settle) at the end.
    pub return_to_centre: bool,
}

impl SweepPlan {
    /// A plan over `n` evenly spaced offsets from `-half_range_um` to `+half_range_um`
    /// (`n` from `step_um`), labelled with the commanded offset, ending at the centre.
    pub fn symmetric(
        axis: Axis,
        centre_um: f64,
        half_range_um: f64,
        step_um: f64,
    ) -> Result<SweepPlan, SweepError> {
        for (what, v) in [("half range", half_range_um), ("step", step_um)] {
            if !(v.is_finite() && v > 0.0) {
                return Err(SweepError::Plan(format!(
                    "sweep {what} must be a positive number of um, not {v}"
                )));
            }
        }
        let n = (2.0 * half_range_um / step_um).round() as usize + 1;
        let offsets_um = (0..n)
            .map(|i| -half_range_um + 2.0 * half_range_um * i as f64 / (n - 1).max(1) as f64)
            .collect();
        Ok(SweepPlan {
            axis,
            centre_um,
            offsets_um,
            settle_timeout_s: 5.0,
            label: Label::Commanded,
            return_to_centre: true,
        })
    }
}

/// The frames of a sweep and their depth labels, um, one to one.
#[derive(Debug, Default)]
pub struct Swept {
    /// The frames, in the plan's order.
    pub frames: Vec<Frame>,
    /// Each frame's label (see [`Label`]), um.
    pub z_um: Vec<f64>,
}

/// Why a sweep stopped; each step error names the step and the offset.
#[derive(Debug, thiserror::Error)]
pub enum SweepError {
    /// The plan makes no sense (nothing moved).
    #[error("{0}")]
    Plan(String),
    /// Moving or settling failed.
    #[error("sweep step {step} (offset {offset_um} um): {source}")]
    Stage {
        /// The step, from 0.
        step: usize,
        /// Its offset, um.
        offset_um: f64,
        /// Why.
        #[source]
        source: StageError,
    },
    /// The camera gave no frame.
    #[error("sweep step {step} (offset {offset_um} um): {source}")]
    Capture {
        /// The step, from 0.
        step: usize,
        /// Its offset, um.
        offset_um: f64,
        /// Why.
        #[source]
        source: CaptureError,
    },
    /// The label asked for is not available at this step.
    #[error("sweep step {step} (offset {offset_um} um): {why}")]
    NoLabel {
        /// The step, from 0.
        step: usize,
        /// Its offset, um.
        offset_um: f64,
        /// What is missing.
        why: &'static str,
    },
    /// Moving back to the centre after the last step failed.
    #[error("moving back to the sweep's centre, {centre_um} um: {source}")]
    Return {
        /// The centre, um.
        centre_um: f64,
        /// Why.
        #[source]
        source: StageError,
    },
}

/// Runs `plan`: for each offset, moves, settles, captures and labels one frame;
/// `on_step` is told each finished step (for a progress bar). Leaves the axis at the
/// centre if the plan says so. Motion it started is the caller's to stop on an error
/// (e.g. [`crate::SerialStage::stop_started`]).
pub fn sweep<S: Stage + ?Sized, C: Camera + ?Sized>(
    stage: &mut S,
    camera: &mut C,
    plan: &SweepPlan,
    mut on_step: impl FnMut(usize),
) -> Result<Swept, SweepError> {
    if plan.offsets_um.is_empty() || !plan.centre_um.is_finite() {
        return Err(SweepError::Plan(format!(
            "a sweep needs at least one offset and a finite centre (centre {} um, {} offsets)",
            plan.centre_um,
            plan.offsets_um.len()
        )));
    }
    if let Some(bad) = plan.offsets_um.iter().find(|o| !o.is_finite()) {
        return Err(SweepError::Plan(format!(
            "sweep offset {bad} is not a number of um"
        )));
    }
    let axis = plan.axis;
    let mut out = Swept {
        frames: Vec::with_capacity(plan.offsets_um.len()),
        z_um: Vec::with_capacity(plan.offsets_um.len()),
    };
    for (step, &offset_um) in plan.offsets_um.iter().enumerate() {
        let stage_err = |source| SweepError::Stage {
            step,
            offset_um,
            source,
        };
        stage
            .move_to(axis, plan.centre_um + offset_um)
            .map_err(stage_err)?;
        let settled = stage
            .wait_settled(AxisSelect::One(axis), plan.settle_timeout_s)
            .map_err(stage_err)?;
        let frame = camera.capture().map_err(|source| SweepError::Capture {
            step,
            offset_um,
            source,
        })?;
        let no_label = |why| SweepError::NoLabel {
            step,
            offset_um,
            why,
        };
        let z = match plan.label {
            Label::Commanded => offset_um,
            Label::Settled => settled
                .axis(axis)
                .map(|a| a.position_um - plan.centre_um)
                .filter(|z| z.is_finite())
                .ok_or_else(|| no_label("the controller reports no position of the axis"))?,
            Label::Truth => frame
                .truth
                .map(|t| t.defocus_um)
                .filter(|z| z.is_finite())
                .ok_or_else(|| no_label("the frame has no ground-truth defocus"))?,
        };
        out.frames.push(frame);
        out.z_um.push(z);
        on_step(step);
    }
    if plan.return_to_centre {
        let back = |source| SweepError::Return {
            centre_um: plan.centre_um,
            source,
        };
        stage.move_to(axis, plan.centre_um).map_err(back)?;
        stage
            .wait_settled(AxisSelect::One(axis), plan.settle_timeout_s)
            .map_err(back)?;
    }
    Ok(out)
}
