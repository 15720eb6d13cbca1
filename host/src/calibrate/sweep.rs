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
        /// Why (boxed: a stage error is large).
        #[source]
        source: Box<StageError>,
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
        /// Why (boxed: a stage error is large).
        #[source]
        source: Box<StageError>,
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
            source: Box::new(source),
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
            source: Box::new(source),
        };
        stage.move_to(axis, plan.centre_um).map_err(back)?;
        stage
            .wait_settled(AxisSelect::One(axis), plan.settle_timeout_s)
            .map_err(back)?;
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frames::{GroundTruth, Pixels};
    use crate::stage::{StageInfo, StageStatus};
    use zfocus_protocol::LinkStats;

    /// A piezo that settles `lag_um` short of where it was sent, and records its moves.
    struct Piezo {
        at_um: f64,
        lag_um: f64,
        moves: Vec<f64>,
        refuse_at: Option<usize>,
    }

    impl Piezo {
        fn new(lag_um: f64) -> Piezo {
            Piezo {
                at_um: 50.0,
                lag_um,
                moves: Vec::new(),
                refuse_at: None,
            }
        }
        fn status(&self) -> StageStatus {
            StageStatus {
                controller_time_s: 0.0,
                axes: vec![crate::stage::AxisState {
                    axis: Axis::Piezo,
                    position_um: self.at_um,
                    target_um: self.at_um,
                    speed_um_per_s: 1000.0,
                    moving: false,
                    homed: true,
                    fault: None,
                }],
                faults: Vec::new(),
                link: LinkStats::default(),
            }
        }
    }

    impl Stage for Piezo {
        fn info(&mut self) -> Result<StageInfo, StageError> {
            unimplemented!("the sweep does not ask")
        }
        fn status(&mut self) -> Result<StageStatus, StageError> {
            Ok(Piezo::status(self))
        }
        fn move_to(&mut self, axis: Axis, position_um: f64) -> Result<(), StageError> {
            if self.refuse_at == Some(self.moves.len()) {
                return Err(StageError::NoSuchAxis { axis });
            }
            self.moves.push(position_um);
            self.at_um = position_um - self.lag_um;
            Ok(())
        }
        fn move_by(&mut self, _: Axis, _: f64) -> Result<(), StageError> {
            unimplemented!()
        }
        fn set_speed(&mut self, _: Axis, _: f64) -> Result<(), StageError> {
            unimplemented!()
        }
        fn stop(&mut self, _: AxisSelect) -> Result<(), StageError> {
            Ok(())
        }
        fn home(&mut self, _: Axis) -> Result<(), StageError> {
            unimplemented!()
        }
        fn clear_faults(&mut self) -> Result<(), StageError> {
            Ok(())
        }
        fn wait_settled(&mut self, _: AxisSelect, _: f64) -> Result<StageStatus, StageError> {
            Ok(Piezo::status(self))
        }
    }

    /// A camera whose frames know the defocus `truth` says (or nothing), and count.
    struct Cam {
        n: usize,
        truth: Option<f64>,
    }

    impl Camera for Cam {
        fn capture(&mut self) -> Result<Frame, CaptureError> {
            self.n += 1;
            Ok(Frame {
                index: self.n - 1,
                timestamp_s: 0.0,
                width_px: 2,
                height_px: 2,
                bit_depth: 8,
                pixels: Pixels::Gray8(vec![0; 4]),
                truth: self.truth.map(|d| GroundTruth {
                    defocus_um: d,
                    stage_z_um: None,
                    manipulator_um: None,
                    pose: None,
                }),
                notes: Vec::new(),
            })
        }
    }

    #[test]
    fn a_symmetric_plan_spans_the_range_and_the_labels_follow_the_choice() {
        let mut plan = SweepPlan::symmetric(Axis::Piezo, 50.0, 1.0, 0.5).unwrap();
        assert_eq!(plan.offsets_um, vec![-1.0, -0.5, 0.0, 0.5, 1.0]);
        let mut stage = Piezo::new(0.004);
        let mut cam = Cam {
            n: 0,
            truth: Some(0.25),
        };
        let mut steps = Vec::new();
        let s = sweep(&mut stage, &mut cam, &plan, |i| steps.push(i)).unwrap();
        assert_eq!(s.z_um, plan.offsets_um);
        assert_eq!(s.frames.len(), 5);
        assert_eq!(steps, vec![0, 1, 2, 3, 4]);
        // Five steps, then back to the centre.
        assert_eq!(stage.moves, vec![49.0, 49.5, 50.0, 50.5, 51.0, 50.0]);

        plan.label = Label::Settled;
        plan.return_to_centre = false;
        let s = sweep(&mut Piezo::new(0.004), &mut cam, &plan, |_| ()).unwrap();
        for (z, o) in s.z_um.iter().zip(&plan.offsets_um) {
            assert!((z - (o - 0.004)).abs() < 1e-12, "{z} for offset {o}");
        }
        plan.label = Label::Truth;
        let s = sweep(&mut Piezo::new(0.0), &mut cam, &plan, |_| ()).unwrap();
        assert_eq!(s.z_um, vec![0.25; 5]);
    }

    #[test]
    fn a_truth_label_from_a_camera_without_truth_is_an_error_naming_the_step() {
        let mut plan = SweepPlan::symmetric(Axis::Piezo, 50.0, 1.0, 1.0).unwrap();
        plan.label = Label::Truth;
        let mut cam = Cam { n: 0, truth: None };
        let err = sweep(&mut Piezo::new(0.0), &mut cam, &plan, |_| ()).unwrap_err();
        assert!(matches!(err, SweepError::NoLabel { step: 0, .. }), "{err}");
        assert!(err.to_string().contains("offset -1 um"), "{err}");
    }

    #[test]
    fn a_failed_move_stops_the_sweep_at_that_step() {
        let plan = SweepPlan::symmetric(Axis::Piezo, 50.0, 1.0, 0.5).unwrap();
        let mut stage = Piezo::new(0.0);
        stage.refuse_at = Some(2);
        let mut cam = Cam { n: 0, truth: None };
        let err = sweep(&mut stage, &mut cam, &plan, |_| ()).unwrap_err();
        assert!(matches!(err, SweepError::Stage { step: 2, .. }), "{err}");
        assert_eq!(cam.n, 2, "no frame after the failed move");
    }

    #[test]
    fn plans_that_make_no_sense_are_refused_before_anything_moves() {
        for (half, step) in [
            (0.0, 0.1),
            (1.0, -0.1),
            (f64::NAN, 0.1),
            (1.0, f64::INFINITY),
        ] {
            assert!(SweepPlan::symmetric(Axis::Piezo, 50.0, half, step).is_err());
        }
        let mut plan = SweepPlan::symmetric(Axis::Piezo, 50.0, 1.0, 0.5).unwrap();
        plan.offsets_um[1] = f64::NAN;
        let mut stage = Piezo::new(0.0);
        let err = sweep(&mut stage, &mut Cam { n: 0, truth: None }, &plan, |_| ()).unwrap_err();
        assert!(matches!(err, SweepError::Plan(_)), "{err}");
        plan.offsets_um.clear();
        assert!(sweep(&mut stage, &mut Cam { n: 0, truth: None }, &plan, |_| ()).is_err());
        assert!(stage.moves.is_empty());
    }
}
