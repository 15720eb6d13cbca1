//! Pipette visual servoing (issue 7): bring a micropipette's tip into the focal plane
//! with the manipulator's z-axis, from one camera.
//!
//! 1. **Coarse** (paper 2): the depth classifier reads one frame and gives the tip's
//!    depth class; the manipulator moves by the probability-weighted depth (the class
//!    centres weighted by their softmax probabilities, paper 2's classes 30 um apart),
//!    aiming [`ServoOptions::approach_margin_um`] *above* the focal plane, so the tip
//!    always finishes its approach from above. Repeat until the class is the central
//!    one (or, after a move, the class just above it with its weighted depth inside it:
//!    the fine search below reaches it).
//! 2. **Fine**: the tip is found in the image from the pipette's outline
//!    ([`crate::vision::locate_tip`]); a focus measure over a small tip-centred region
//!    is scored at the present height and [`ServoOptions::fine_step_um`] and twice that
//!    below it; a Gaussian through the three scores (a parabola through their logs)
//!    gives the height of the sharpest tip region, and the move goes there, corrected
//!    by [`ServoOptions::roi_peak_offset_um`] (the sharpest tip region is not exactly
//!    the tip's focus: the region also holds the rising body, see
//!    [`calibrate_roi_offset`]).
//! 3. **Verify**: one more frame: the tip still in the frame and the classifier's
//!    probability-weighted depth within one class width of focus.
//!
//! Safety, checked before anything moves:
//! - the tip is never sent below [`ServoOptions::floor_um`] (the dish bottom): a move
//!   below it is refused and the run stops, reporting why;
//! - within [`ServoOptions::slow_zone_um`] of the floor the axis moves at
//!   [`ServoOptions::slow_speed_um_per_s`], elsewhere at
//!   [`ServoOptions::speed_um_per_s`];
//! - the run stops (the axis is told to stop) when the classifier's confidence falls
//!   below [`ServoOptions::min_confidence`] or the tip leaves the frame, and reports
//!   the frame and the figures;
//! - only the manipulator moves.
//!
//! Coordinates: the manipulator's z increases upwards (away from the dish); the tip's
//! defocus is positive above the focal plane, so a tip at defocus `d` is in focus after
//! a move of `-d`.

use std::time::Instant;

use serde::Serialize;
use zfocus_protocol::{Axis, AxisSelect};

use crate::calibrate::frame_view;
use crate::camera::{Camera, CaptureError};
use crate::cnn::CnnError;
use crate::fit::Misfit;
use crate::frames::Frame;
use crate::stage::{Stage, StageError};
use crate::vision::{locate_tip, measure_all, FocusMeasure, Tip, TipConfig};

mod bench;
mod classifier;

pub use bench::{
    bench, calibrate_roi_offset, place, ServoBench, CALIBRATION_STARTS_UM, SUCCESS_UM,
};
pub use classifier::{check_classifier, DepthClass, DepthClassifier};

/// How a servo run behaves. Positions are the manipulator's, um.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ServoOptions {
    /// The lowest position the tip may be sent to (the dish bottom), um.
    pub floor_um: f64,
    /// Coarse moves aim this far above the focal plane, so the last approach is from
    /// above, um (0: aim at the plane).
    pub approach_margin_um: f64,
    /// Within this distance of the floor the axis moves slowly, um.
    pub slow_zone_um: f64,
    /// Speed in the slow zone, um/s.
    pub slow_speed_um_per_s: f64,
    /// Speed elsewhere, um/s.
    pub speed_um_per_s: f64,
    /// The run stops when the classifier's top probability falls below this.
    pub min_confidence: f64,
    /// Coarse moves before giving up.
    pub max_coarse: usize,
    /// Spacing of the fine search's three heights, um.
    pub fine_step_um: f64,
    /// Side of the square tip-centred region, pixels.
    pub roi_px: usize,
    /// The focus measure scored over that region.
    pub measure: FocusMeasure,
    /// Tip defocus at which the region's score peaks, um (negative: the region is
    /// sharpest with the tip below focus); see [`calibrate_roi_offset`].
    pub roi_peak_offset_um: f64,
    /// How the tip is found.
    pub tip: TipConfig,
}

/// [`ServoOptions::roi_peak_offset_um`] measured on the simulated rig's pipette (35 degree
/// tilt, 4x / NA 0.13, 32 px region, Laplacian variance) by [`calibrate_roi_offset`]
/// (`zfocus servo --sim --roi-offset-um auto --json`, seed 3: -14.68 um).
pub const SIM_ROI_PEAK_OFFSET_UM: f64 = -14.7;

impl ServoOptions {
    /// Defaults around a floor at `floor_um`: a 12 um approach margin, 50 um/s within
    /// 50 um of the floor and 1 mm/s elsewhere, stop below 25 % confidence, 4 coarse
    /// moves, fine steps of 25 um, a 32 px region scored by the Laplacian variance.
    ///
    /// The step and the margin go together. A coarse move lands `margin +- 12` um above
    /// focus (the classifier's probability-weighted depth is off by up to 12 um), and
    /// on the simulated pipette the three-point search finds the region's peak to
    /// +-1.5 um from anywhere 2..26 um above focus with 25 um steps (but from only
    /// -6..+18 um with 15 um steps).
    pub fn with_floor(floor_um: f64) -> ServoOptions {
        ServoOptions {
            floor_um,
            approach_margin_um: 12.0,
            slow_zone_um: 50.0,
            slow_speed_um_per_s: 50.0,
            speed_um_per_s: 1000.0,
            min_confidence: 0.25,
            max_coarse: 4,
            fine_step_um: 25.0,
            roi_px: 32,
            measure: FocusMeasure::LaplacianVariance,
            roi_peak_offset_um: SIM_ROI_PEAK_OFFSET_UM,
            tip: TipConfig::default(),
        }
    }

    /// Checks every option, naming the first bad one.
    pub fn validate(&self) -> Result<(), ServoError> {
        let positive = |name: &'static str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(ServoError::BadOption {
                    name,
                    value: v,
                    need: "a finite number above 0",
                })
            }
        };
        positive("speed_um_per_s", self.speed_um_per_s)?;
        positive("slow_speed_um_per_s", self.slow_speed_um_per_s)?;
        positive("fine_step_um", self.fine_step_um)?;
        for (name, v) in [
            ("floor_um", self.floor_um),
            ("roi_peak_offset_um", self.roi_peak_offset_um),
        ] {
            if !v.is_finite() {
                return Err(ServoError::BadOption {
                    name,
                    value: v,
                    need: "a finite position",
                });
            }
        }
        for (name, v) in [
            ("approach_margin_um", self.approach_margin_um),
            ("slow_zone_um", self.slow_zone_um),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(ServoError::BadOption {
                    name,
                    value: v,
                    need: "a finite number >= 0",
                });
            }
        }
        if !(self.min_confidence.is_finite() && (0.0..1.0).contains(&self.min_confidence)) {
            return Err(ServoError::BadOption {
                name: "min_confidence",
                value: self.min_confidence,
                need: "in [0, 1)",
            });
        }
        if !(8..=512).contains(&self.roi_px) {
            return Err(ServoError::BadOption {
                name: "roi_px",
                value: self.roi_px as f64,
                need: "8..=512 pixels",
            });
        }
        if self.max_coarse == 0 {
            return Err(ServoError::BadOption {
                name: "max_coarse",
                value: 0.0,
                need: "at least 1",
            });
        }
        Ok(())
    }
}

/// What can stop a servo run with an error (a stop for safety is an [`Outcome`] with
/// [`ServoOutcome::stopped`] set, not an error).
#[derive(Debug, thiserror::Error)]
pub enum ServoError {
    /// The stage failed.
    #[error(transparent)]
    Stage(#[from] StageError),
    /// The camera failed.
    #[error(transparent)]
    Camera(#[from] CaptureError),
    /// The classifier failed.
    #[error("depth classifier: {0}")]
    Cnn(#[from] CnnError),
    /// The classifier does not suit the camera's frames (size, scene, kind).
    #[error(transparent)]
    Misfit(#[from] Misfit),
    /// The model has no depth head.
    #[error(
        "{0} has no depth_um head: the servo needs a depth classifier (models/pipette-depth.onnx)"
    )]
    NoDepthHead(String),
    /// An option out of range.
    #[error("servo {name} {value} must be {need}")]
    BadOption {
        /// The option.
        name: &'static str,
        /// Its value.
        value: f64,
        /// What it must be.
        need: &'static str,
    },
    /// The controller has no manipulator, or the start is below the floor.
    #[error("{0}")]
    Setup(String),
}

/// Why a run stopped for safety.
#[derive(Debug, Clone, PartialEq, Serialize, thiserror::Error)]
#[serde(tag = "reason", rename_all = "snake_case")]
pub enum StopReason {
    /// The classifier's top probability fell below the minimum.
    #[error("the classifier's confidence collapsed on frame {frame}: {confidence:.2} < {min:.2}")]
    ConfidenceCollapsed {
        /// The frame (from 1).
        frame: usize,
        /// Its top probability.
        confidence: f64,
        /// The minimum.
        min: f64,
    },
    /// The tip is not in the frame.
    #[error("lost the tip on frame {frame}: {detail}")]
    TipLost {
        /// The frame (from 1).
        frame: usize,
        /// What the tip finder said.
        detail: String,
    },
    /// A move would take the tip below the floor.
    #[error(
        "{what} needs the tip at {z_um:.2} um, below the floor at {floor_um:.2} um; \
         refused before moving"
    )]
    BelowFloor {
        /// What needed it.
        what: String,
        /// The position.
        z_um: f64,
        /// The floor.
        floor_um: f64,
    },
    /// A move lies outside the axis's soft limits.
    #[error("{what} needs the manipulator at {z_um:.2} um, outside {min_um:.2}..={max_um:.2} um; refused before moving")]
    OutOfRange {
        /// What needed it.
        what: String,
        /// The position.
        z_um: f64,
        /// Lower soft limit.
        min_um: f64,
        /// Upper soft limit.
        max_um: f64,
    },
    /// The coarse phase never reached the central class.
    #[error("no central depth class after {moves} coarse moves")]
    NoConvergence {
        /// Coarse moves made.
        moves: usize,
    },
}

/// One frame of a run.
#[derive(Debug, Clone, Serialize)]
pub struct ServoStep {
    /// Frame number, from 1.
    pub frame: usize,
    /// `coarse`, `fine` or `verify`.
    pub phase: &'static str,
    /// Commanded manipulator position at exposure, um.
    pub z_um: f64,
    /// The classifier's reading (coarse and verify frames).
    pub class: Option<DepthClass>,
    /// The tip in the image, pixels.
    pub tip_px: Option<[f64; 2]>,
    /// The tip region's focus score (fine and verify frames).
    pub roi_score: Option<f64>,
    /// True tip defocus at exposure, um, where the camera knows it.
    pub true_defocus_um: Option<f64>,
}

/// What a run did and where it ended.
#[derive(Debug, Clone, Serialize)]
pub struct ServoOutcome {
    /// Whether the tip was brought into focus and verified.
    pub converged: bool,
    /// Why it stopped early, if it did.
    pub stopped: Option<StopReason>,
    /// Frames taken.
    pub frames: usize,
    /// Coarse moves made.
    pub coarse_moves: usize,
    /// Total commanded travel, um.
    pub travel_um: f64,
    /// Manipulator position at the start and at the end, um.
    pub start_um: f64,
    /// At the end, um.
    pub final_um: f64,
    /// The lowest position commanded during the run, um (never below the floor).
    pub lowest_um: f64,
    /// The floor, um.
    pub floor_um: f64,
    /// True tip defocus at the start and at the end, um, where the camera knows it.
    pub start_defocus_um: Option<f64>,
    /// At the end, um.
    pub final_defocus_um: Option<f64>,
    /// Time on the controller's clock, s.
    pub elapsed_s: f64,
    /// Host wall time, s.
    pub wall_s: f64,
    /// Every frame.
    pub trace: Vec<ServoStep>,
}

/// One servo run: the stage, the camera, the classifier and the run's bookkeeping.
struct Run<'a, S: ?Sized, C: ?Sized, K: ?Sized> {
    stage: &'a mut S,
    camera: &'a mut C,
    classifier: &'a mut K,
    o: ServoOptions,
    min_um: f64,
    max_um: f64,
    z_um: f64,
    lowest_um: f64,
    travel_um: f64,
    coarse_moves: usize,
    trace: Vec<ServoStep>,
}

const AXIS: Axis = Axis::Manipulator;

impl<S: Stage + ?Sized, C: Camera + ?Sized, K: DepthClassifier + ?Sized> Run<'_, S, C, K> {
    /// Reads the manipulator's limits and position: the start of a run. Also checks
    /// the options, that the axis is homed and that the start is not below the floor.
    fn open<'a>(
        stage: &'a mut S,
        camera: &'a mut C,
        classifier: &'a mut K,
        o: &ServoOptions,
    ) -> Result<Run<'a, S, C, K>, ServoError> {
        o.validate()?;
        let info = stage.info()?;
        let desc = *info.axis(AXIS).ok_or_else(|| {
            ServoError::Setup(
                "the controller has no manipulator axis (see `zfocus stage info`)".into(),
            )
        })?;
        let status = stage.status()?;
        let state = *status.axis(AXIS).ok_or_else(|| {
            ServoError::Setup("the controller reports no manipulator state".into())
        })?;
        if !state.homed {
            return Err(ServoError::Setup(
                "the manipulator is not homed: `zfocus stage home manipulator` first".into(),
            ));
        }
        if state.target_um < o.floor_um {
            return Err(ServoError::Setup(format!(
                "the manipulator is at {:.2} um, below the floor at {:.2} um: raise it by hand or lower --floor-um",
                state.target_um, o.floor_um
            )));
        }
        Ok(Run {
            stage,
            camera,
            classifier,
            o: *o,
            min_um: desc.min_um,
            max_um: desc.max_um,
            z_um: state.target_um,
            lowest_um: state.target_um,
            travel_um: 0.0,
            coarse_moves: 0,
            trace: Vec::new(),
        })
    }

    fn capture(&mut self) -> Result<(Frame, Option<f64>), ServoError> {
        let frame = self.camera.capture()?;
        let truth = frame.truth.map(|t| t.defocus_um);
        Ok((frame, truth))
    }

    /// Refuses a position below the floor or outside the soft limits.
    fn check(&self, what: &str, z_um: f64) -> Result<(), StopReason> {
        if !(z_um.is_finite() && z_um >= self.o.floor_um) {
            return Err(StopReason::BelowFloor {
                what: what.to_owned(),
                z_um,
                floor_um: self.o.floor_um,
            });
        }
        if !(z_um >= self.min_um && z_um <= self.max_um) {
            return Err(StopReason::OutOfRange {
                what: what.to_owned(),
                z_um,
                min_um: self.min_um,
                max_um: self.max_um,
            });
        }
        Ok(())
    }

    /// Moves to `z_um` (checked first) at the speed its zone allows and waits.
    fn move_to(&mut self, what: &str, z_um: f64) -> Result<Result<(), StopReason>, ServoError> {
        if let Err(stop) = self.check(what, z_um) {
            return Ok(Err(stop));
        }
        let distance = (z_um - self.z_um).abs();
        if distance < 0.04 {
            return Ok(Ok(()));
        }
        // The lowest point of a straight move is its lower end.
        let near_floor = z_um.min(self.z_um) - self.o.floor_um <= self.o.slow_zone_um;
        let speed = if near_floor {
            self.o.slow_speed_um_per_s
        } else {
            self.o.speed_um_per_s
        };
        self.stage.set_speed(AXIS, speed)?;
        self.stage.move_to(AXIS, z_um)?;
        self.stage
            .wait_settled(AxisSelect::One(AXIS), 2.0 + 1.5 * distance / speed)?;
        self.travel_um += distance;
        self.lowest_um = self.lowest_um.min(z_um);
        self.z_um = z_um;
        Ok(Ok(()))
    }

    fn tip(&self, frame: &Frame) -> Result<Tip, StopReason> {
        let img = frame_view(frame).map_err(|e| StopReason::TipLost {
            frame: self.trace.len() + 1,
            detail: e.to_string(),
        })?;
        locate_tip(&img, &self.o.tip).map_err(|e| StopReason::TipLost {
            frame: self.trace.len() + 1,
            detail: e.to_string(),
        })
    }

    fn roi_score(&self, frame: &Frame, tip: &Tip) -> Result<f64, StopReason> {
        let lost = |detail: String| StopReason::TipLost {
            frame: self.trace.len() + 1,
            detail,
        };
        let img = frame_view(frame).map_err(|e| lost(e.to_string()))?;
        let roi = tip
            .roi(self.o.roi_px, 0.0, img.width(), img.height())
            .ok_or_else(|| {
                lost(format!(
                    "the frame is smaller than the {} px region",
                    self.o.roi_px
                ))
            })?;
        let crop = img.crop(roi).map_err(|e| lost(e.to_string()))?;
        let m = measure_all(&crop).map_err(|e| lost(e.to_string()))?;
        Ok(m.get(self.o.measure))
    }

    /// One frame: the tip (always), the classifier (coarse and verify), the region's
    /// score (fine and verify).
    fn observe(
        &mut self,
        phase: &'static str,
        classify: bool,
        score: bool,
    ) -> Result<Result<ServoStep, StopReason>, ServoError> {
        let (frame, truth) = self.capture()?;
        let mut step = ServoStep {
            frame: self.trace.len() + 1,
            phase,
            z_um: self.z_um,
            class: None,
            tip_px: None,
            roi_score: None,
            true_defocus_um: truth,
        };
        let tip = self.tip(&frame);
        if let Ok(t) = &tip {
            step.tip_px = Some([t.x_px, t.y_px]);
        }
        if classify {
            let c = self.classifier.depth(&frame)?;
            step.class = Some(c);
            if c.confidence < self.o.min_confidence {
                let stop = StopReason::ConfidenceCollapsed {
                    frame: step.frame,
                    confidence: c.confidence,
                    min: self.o.min_confidence,
                };
                self.trace.push(step);
                return Ok(Err(stop));
            }
        }
        let tip = match tip {
            Ok(t) => t,
            Err(stop) => {
                self.trace.push(step);
                return Ok(Err(stop));
            }
        };
        if score {
            match self.roi_score(&frame, &tip) {
                Ok(s) => step.roi_score = Some(s),
                Err(stop) => {
                    self.trace.push(step);
                    return Ok(Err(stop));
                }
            }
        }
        self.trace.push(step.clone());
        Ok(Ok(step))
    }

    /// The fine search from here, where a frame scored `first`: two more frames
    /// [`ServoOptions::fine_step_um`] and twice that lower, and the height of the
    /// Gaussian peak of the three scores.
    fn fine_peak(&mut self, first: f64) -> Result<Result<f64, StopReason>, ServoError> {
        let z0 = self.z_um;
        let step = self.o.fine_step_um;
        if let Err(stop) = self.check("the fine search", z0 - 2.0 * step) {
            return Ok(Err(stop));
        }
        let mut scores = vec![(z0, first)];
        for k in 1..=2 {
            let z = z0 - step * f64::from(k);
            if let Err(stop) = self.move_to("the fine search", z)? {
                return Ok(Err(stop));
            }
            match self.observe("fine", false, true)? {
                Ok(here) => scores.push((z, here.roi_score.unwrap_or(f64::NAN))),
                Err(stop) => return Ok(Err(stop)),
            }
        }
        Ok(Ok(gaussian_peak(&scores, step)))
    }

    /// Coarse, fine, verify; `Err` is a safety stop.
    fn servo(&mut self) -> Result<Result<(), StopReason>, ServoError> {
        macro_rules! stop_on {
            ($e:expr) => {
                match $e? {
                    Ok(v) => v,
                    Err(stop) => return Ok(Err(stop)),
                }
            };
        }
        // Coarse: until the class is central; the first fine frame is the last coarse one.
        let here = loop {
            let step = stop_on!(self.observe("coarse", true, true));
            let Some(c) = step.class else {
                return Ok(Err(StopReason::NoConvergence {
                    moves: self.coarse_moves,
                }));
            };
            // After a coarse move aimed above focus, the class just above the central
            // one with its weighted depth inside it is close enough: the fine search
            // starts from the top down and reaches 26 um above focus.
            let just_above = self.coarse_moves > 0
                && (c.centre_um - c.width_um).abs() < 1e-6
                && c.mean_um <= c.width_um;
            if c.central || just_above {
                if self.coarse_moves > 0 {
                    break step;
                }
                // Central from the start: the tip is anywhere within the class, so place
                // it as a coarse move would (no extra frame: the fine search's first
                // frame is taken there).
                let target = self.z_um - c.mean_um + self.o.approach_margin_um;
                stop_on!(self.move_to("the move above focus", target));
                let first = stop_on!(self.observe("fine", false, true));
                break first;
            }
            if self.coarse_moves >= self.o.max_coarse {
                return Ok(Err(StopReason::NoConvergence {
                    moves: self.coarse_moves,
                }));
            }
            let target = self.z_um - c.mean_um + self.o.approach_margin_um;
            self.coarse_moves += 1;
            stop_on!(self.move_to(&format!("coarse move {}", self.coarse_moves), target));
        };
        let peak = stop_on!(self.fine_peak(here.roi_score.unwrap_or(f64::NAN)));
        let target = peak - self.o.roi_peak_offset_um;
        stop_on!(self.move_to("the move into focus", target));
        let v = stop_on!(self.observe("verify", true, true));
        // The classifier's neighbours overlap near a class boundary (paper 2's errors are
        // all to adjacent classes), so the check is loose: within one class of focus.
        if !v.class.is_some_and(|c| c.mean_um.abs() <= c.width_um) {
            return Ok(Err(StopReason::NoConvergence {
                moves: self.coarse_moves,
            }));
        }
        Ok(Ok(()))
    }
}

/// The height of the peak of a Gaussian through three `(z, score)` points (a parabola
/// through the logs of the scores), kept within one `step` of the sampled heights; the
/// best sample when the scores do not make a peak.
pub fn gaussian_peak(points: &[(f64, f64)], step: f64) -> f64 {
    let best = points
        .iter()
        .copied()
        .filter(|p| p.1.is_finite())
        .max_by(|a, b| a.1.total_cmp(&b.1))
        .map_or(f64::NAN, |p| p.0);
    if points.len() != 3 || points.iter().any(|p| !(p.1 > 0.0 && p.1.is_finite())) {
        return best;
    }
    let (lo, hi) = points
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), p| {
            (l.min(p.0), h.max(p.0))
        });
    let [(x1, y1), (x2, y2), (x3, y3)] = [
        (points[0].0, points[0].1.ln()),
        (points[1].0, points[1].1.ln()),
        (points[2].0, points[2].1.ln()),
    ];
    // Vertex of the parabola through the three points.
    let d = (x1 - x2) * (x1 - x3) * (x2 - x3);
    let a = (x3 * (y2 - y1) + x2 * (y1 - y3) + x1 * (y3 - y2)) / d;
    let b = (x3 * x3 * (y1 - y2) + x2 * x2 * (y3 - y1) + x1 * x1 * (y2 - y3)) / d;
    if !(a < 0.0 && a.is_finite() && b.is_finite()) {
        return best;
    }
    (-b / (2.0 * a)).clamp(lo - step, hi + step)
}

/// Brings the pipette's tip into focus from where the manipulator is now.
pub fn servo<S, C, K>(
    stage: &mut S,
    camera: &mut C,
    classifier: &mut K,
    options: &ServoOptions,
) -> Result<ServoOutcome, ServoError>
where
    S: Stage + ?Sized,
    C: Camera + ?Sized,
    K: DepthClassifier + ?Sized,
{
    check_classifier(camera, classifier)?;
    let started = Instant::now();
    let start_time_s = stage.status()?.controller_time_s;
    let start_defocus_um = camera.true_defocus_um()?;
    let mut run = Run::open(stage, camera, classifier, options)?;
    let start_um = run.z_um;
    let result = run.servo();
    let stopped = match result {
        Ok(Ok(())) => None,
        Ok(Err(stop)) => {
            // A safety stop: make sure nothing is still moving.
            run.stage.stop(AxisSelect::One(AXIS))?;
            Some(stop)
        }
        Err(e) => {
            let _ = run.stage.stop(AxisSelect::One(AXIS));
            return Err(e);
        }
    };
    let final_defocus_um = run.camera.true_defocus_um()?;
    let end = run.stage.status()?;
    Ok(ServoOutcome {
        converged: stopped.is_none(),
        stopped,
        frames: run.trace.len(),
        coarse_moves: run.coarse_moves,
        travel_um: run.travel_um,
        start_um,
        final_um: run.z_um,
        lowest_um: run.lowest_um,
        floor_um: options.floor_um,
        start_defocus_um,
        final_defocus_um,
        elapsed_s: end.controller_time_s - start_time_s,
        wall_s: started.elapsed().as_secs_f64(),
        trace: run.trace,
    })
}

/// The fine search alone, from where the manipulator is now (a tip already near focus):
/// three frames, and the height at which the tip region is sharpest, um (subtract
/// [`ServoOptions::roi_peak_offset_um`] for the tip's focus); `Err` is a safety stop.
pub fn fine_search<S, C>(
    stage: &mut S,
    camera: &mut C,
    options: &ServoOptions,
) -> Result<Result<f64, StopReason>, ServoError>
where
    S: Stage + ?Sized,
    C: Camera + ?Sized,
{
    struct NoClassifier;
    impl DepthClassifier for NoClassifier {
        fn depth(&mut self, _: &Frame) -> Result<DepthClass, ServoError> {
            Err(ServoError::Setup(
                "the fine search classifies no frame".into(),
            ))
        }
    }
    let mut none = NoClassifier;
    let mut run = Run::open(stage, camera, &mut none, options)?;
    let first = match run.observe("fine", false, true)? {
        Ok(s) => s.roi_score.unwrap_or(f64::NAN),
        Err(stop) => return Ok(Err(stop)),
    };
    run.fine_peak(first)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_gaussian_peak_of_a_sampled_gaussian_is_exact() {
        let g = |z: f64| 100.0 * (-(z + 7.0) * (z + 7.0) / (2.0 * 25.0 * 25.0)).exp();
        for z0 in [10.0, 0.0, -12.0] {
            let pts: Vec<_> = [z0, z0 - 15.0, z0 - 30.0]
                .iter()
                .map(|&z| (z, g(z)))
                .collect();
            let p = gaussian_peak(&pts, 15.0);
            assert!((p + 7.0).abs() < 1e-6, "from {z0}: {p}");
        }
        // A peak far outside is kept within one step of the samples.
        let pts: Vec<_> = [60.0, 45.0, 30.0].iter().map(|&z| (z, g(z))).collect();
        assert_eq!(gaussian_peak(&pts, 15.0), 15.0);
        // No peak (a valley): the best sample.
        let pts = [(0.0, 5.0), (1.0, 1.0), (2.0, 4.0)];
        assert_eq!(gaussian_peak(&pts, 1.0), 0.0);
    }
}
