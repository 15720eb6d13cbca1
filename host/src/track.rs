//! The z-tracking loop (paper 1, Fig. 4 and "Depth Estimation and Tracking"): each frame
//! -> a depth estimate (GPR, CNN or the hybrid, [`crate::hybrid`]) -> measurements sent to
//! the controller's Kalman filter (eqs. 10-11), stamped with the frame's exposure time on
//! the controller's clock -> the fused estimate read back, and with the focus lock on, the
//! piezo following the object.
//!
//! This module owns the loop and its figures (RMSE against truth where the camera knows
//! it, lock losses, rejection runs). It runs over any [`Camera`] whose frames carry the
//! controller's time and any [`SerialStage`] (the filter runs in the controller); it does
//! not build models, rigs or cameras (the caller does: `zfocus track`, the demo, tests).

use std::time::Duration;

use zfocus_protocol::{FocusState, LockPhase, MeasurementKind, Rejection};

use crate::autofocus::FocusLockStage;
use crate::camera::{Camera, CaptureError};
use crate::frames::Frame;
use crate::hybrid::{
    EstimateTimings, Estimator, FrameEstimate, HybridError, HybridEstimator, Kind, RunFrame,
};
use crate::link::LinkTimings;
use crate::stage::{SerialStage, Stage, StageError, StageSession};

/// What a tracking run does.
#[derive(Debug, Clone, PartialEq)]
pub struct TrackOptions {
    /// The estimator whose measurements go to the controller.
    pub estimator: Estimator,
    /// Frames to track.
    pub frames: usize,
    /// Engage the focus lock on this defocus, um (released at the end).
    pub lock_target_um: Option<f64>,
    /// Processing latency let pass on the stage's clock between a frame's estimate and
    /// its measurement (a stepped rig's stand-in for the host's compute time; zero on
    /// hardware, where the time is really spent).
    pub latency: Duration,
    /// Keep every frame's estimates ([`TrackRun::run`]) for [`crate::hybrid::compare`].
    pub keep_estimates: bool,
}

/// One tracked frame.
#[derive(Debug, Clone, PartialEq)]
pub struct TrackRow {
    /// The frame's index.
    pub frame: usize,
    /// Its exposure time, s since the camera started.
    pub time_s: f64,
    /// True defocus, um (NaN when the camera does not know it).
    pub truth_um: f64,
    /// The estimator's own depth, um (NaN if it gave none).
    pub raw_um: f64,
    /// The sigma sent with the absolute measurement, um (NaN if none was sent).
    pub raw_sigma_um: f64,
    /// The controller's fused defocus after the frame, um (None before the filter starts).
    pub fused_um: Option<f64>,
    /// Its standard deviation, um.
    pub fused_sigma_um: Option<f64>,
    /// The stage (mount) position at exposure, um (NaN when unknown): with the piezo on
    /// the manipulator, both axes' motion.
    pub piezo_um: f64,
    /// The manipulator's position at exposure, um (NaN when unknown).
    pub manipulator_um: f64,
    /// Offload moves the controller's lock had started by this frame, since the run began.
    pub handovers: u32,
    /// "fused", "none" (nothing sent), the filter's first rejection's name, or
    /// [`OUT_OF_RANGE`] (fused, but outside the model's calibration: sent with the GP's
    /// own sigma times [`crate::hybrid::OUT_OF_RANGE_SIGMA_FACTOR`]).
    pub status: &'static str,
    /// The lock's phase after the frame: idle, acquiring, locked, saturated or lost.
    pub lock: &'static str,
    /// From the frame's exposure to its last measurement leaving the host, s, on the
    /// host's clock (NaN for a camera that cannot say: the simulated ones).
    pub latency_s: f64,
    /// The estimate once the gate's verdict on the frame is settled, um
    /// ([`crate::replay::settle`]: a rejection the next estimate confirmed as motion
    /// settles at the measurement). [`Tracker::step`] gives `fused_um`; the run settles it.
    pub settled_um: Option<f64>,
}

/// Where one frame's way from the host's memory to the controller went, on the host's
/// wall clock ([`TrackStep::timings`]; `zfocus track --latency`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct FrameTimings {
    /// The frame's exposure time on the controller's clock, µs (what its measurements
    /// carry, and what the controller's [`zfocus_firmware::LoopTrace`] is keyed by).
    pub frame_time_us: u64,
    /// Locate, measure, CNN and estimate.
    pub estimate: EstimateTimings,
    /// The frame's measurement requests, summed (encode, send, wait, decode); `None`
    /// where the stage has no zfocus link (the host runs the filter).
    pub link: Option<LinkTimings>,
    /// Measurements sent.
    pub measurements: u32,
    /// From the frame being available to the host (the capture returned) until the
    /// controller's answer to its last measurement was in: the controller has fused it
    /// and, with the lock engaged, set the piezo's new target. Without `paused`.
    pub acked: Duration,
    /// Wall-clock time spent letting [`TrackOptions::latency`] pass on a stepped rig's
    /// clock (the simulator running its events): a stand-in for compute, not compute, so
    /// it is left out of `acked`.
    pub paused: Duration,
}

/// A finished run: every frame, and what the controller said.
#[derive(Debug, Clone)]
pub struct TrackRun {
    /// One row per frame.
    pub rows: Vec<TrackRow>,
    /// Each frame's estimates, when [`TrackOptions::keep_estimates`].
    pub run: Vec<RunFrame>,
    /// Frames until the lock first reported Locked (1-based), if it did.
    pub frames_to_lock: Option<usize>,
    /// Times the lock went to Lost.
    pub lock_losses: usize,
    /// Why, each time.
    pub lost_reasons: Vec<&'static str>,
    /// The longest run of consecutive frames the filter's gate rejected.
    pub longest_rejection_run: usize,
    /// Undecided frames (gate rejections, out-of-range depths) the next estimate confirmed:
    /// steps, not outliers ([`TrackRow::settled_um`]).
    pub reversed: usize,
    /// The filter's state after the last frame.
    pub final_state: FocusState,
    /// Status exchanges that renewed the camera's mapping onto the controller's clock
    /// during the run ([`Camera::keep_in_sync`]; 0 for a simulated camera).
    pub clock_exchanges: usize,
    /// Retransmissions on the link over the run.
    pub retries: u64,
    /// Frames after which the lock was Saturated (the object beyond the drive's reach).
    pub saturated_frames: usize,
    /// Times the lock entered Saturated.
    pub saturations: usize,
    /// Frames after the lock first locked whose phase was not Locked.
    pub frames_out_of_lock: usize,
}

/// Why a run stopped.
#[derive(Debug, thiserror::Error)]
pub enum TrackError {
    /// The stage failed (the link, a refusal).
    #[error(transparent)]
    Stage(#[from] StageError),
    /// The camera gave no frame.
    #[error(transparent)]
    Capture(#[from] CaptureError),
    /// The estimator failed.
    #[error(transparent)]
    Estimate(#[from] HybridError),
    /// The camera's frames carry no time on the controller's clock, which the filter
    /// needs to order and predict them.
    #[error("the camera's frames carry no controller time; the filter cannot use them")]
    NoControllerTime,
    /// The run failed with `error`, and what moved on its behalf was stopped (`stop`:
    /// the lock released, the piezo stopped, or that the stop was not acknowledged).
    #[error("{error}; {stop}")]
    Stopped {
        /// Why the run ended.
        error: Box<TrackError>,
        /// What the stop did.
        stop: crate::stage::StopReport,
    },
}

impl TrackError {
    /// The error that ended the run (inside a [`TrackError::Stopped`]).
    pub fn cause(&self) -> &TrackError {
        match self {
            TrackError::Stopped { error, .. } => error.cause(),
            other => other,
        }
    }
}

fn rms(e: &[f64]) -> f64 {
    (e.iter().map(|x| x * x).sum::<f64>() / e.len().max(1) as f64).sqrt()
}

impl TrackRun {
    /// RMSE of the estimator's own depths against truth, um (over frames with both).
    pub fn raw_rmse_um(&self) -> f64 {
        let e: Vec<f64> = self
            .rows
            .iter()
            .map(|r| r.raw_um - r.truth_um)
            .filter(|e| e.is_finite())
            .collect();
        rms(&e)
    }

    /// RMSE of the controller's fused defocus against truth, um; None if it never ran.
    pub fn fused_rmse_um(&self) -> Option<f64> {
        self.rmse_of(|r| r.fused_um)
    }

    /// RMSE of the settled estimate ([`TrackRow::settled_um`]) against truth, um.
    pub fn settled_rmse_um(&self) -> Option<f64> {
        self.rmse_of(|r| r.settled_um)
    }

    fn rmse_of(&self, estimate: impl Fn(&TrackRow) -> Option<f64>) -> Option<f64> {
        let e: Vec<f64> = self
            .rows
            .iter()
            .filter_map(|r| Some(estimate(r)? - r.truth_um))
            .collect();
        (!e.is_empty()).then(|| rms(&e))
    }

    /// RMS of the true defocus about `target_um` after the lock first locked, um (NaN
    /// if it never locked).
    pub fn lock_residual_um(&self, target_um: f64) -> f64 {
        let after: Vec<f64> = self
            .rows
            .iter()
            .skip(self.frames_to_lock.unwrap_or(self.rows.len()))
            .map(|r| r.truth_um - target_um)
            .collect();
        if after.is_empty() {
            f64::NAN
        } else {
            rms(&after)
        }
    }
}

/// The residual defocus around one handover to the manipulator.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Handover {
    /// Exposure time of the first frame after the controller started the offload move, s.
    pub time_s: f64,
    /// RMS of the true defocus about the lock's target within the window, um.
    pub residual_rms_um: f64,
    /// Largest |true defocus - target| within the window, um.
    pub residual_peak_um: f64,
}

impl TrackRun {
    /// Handovers to the manipulator, each with the true residual about `target_um` from
    /// `window_s` before to `window_s` after it (NaN where the camera knows no truth).
    pub fn handovers(&self, target_um: f64, window_s: f64) -> Vec<Handover> {
        let mut out = Vec::new();
        let mut before = self.rows.first().map_or(0, |r| r.handovers);
        for r in &self.rows {
            if r.handovers == before {
                continue;
            }
            before = r.handovers;
            let near: Vec<f64> = self
                .rows
                .iter()
                .filter(|q| (q.time_s - r.time_s).abs() <= window_s)
                .map(|q| q.truth_um - target_um)
                .filter(|e| e.is_finite())
                .collect();
            let (rms_um, peak_um) = if near.is_empty() {
                (f64::NAN, f64::NAN)
            } else {
                (rms(&near), near.iter().fold(0.0f64, |m, e| m.max(e.abs())))
            };
            out.push(Handover {
                time_s: r.time_s,
                residual_rms_um: rms_um,
                residual_peak_um: peak_um,
            });
        }
        out
    }

    /// The manipulator's total travel over the run, um (0 when unknown).
    pub fn manipulator_travel_um(&self) -> f64 {
        self.rows
            .windows(2)
            .map(|w| (w[1].manipulator_um - w[0].manipulator_um).abs())
            .filter(|d| d.is_finite())
            .sum()
    }
}

impl TrackRun {
    /// RMS of the estimator's own depth about `target_um` after the lock first locked,
    /// um: what the camera saw of the residual (for a camera that knows no truth; it
    /// includes the estimator's own noise). NaN if it never locked.
    pub fn estimated_lock_residual_um(&self, target_um: f64) -> f64 {
        let after: Vec<f64> = self
            .rows
            .iter()
            .skip(self.frames_to_lock.unwrap_or(self.rows.len()))
            .map(|r| r.raw_um - target_um)
            .filter(|e| e.is_finite())
            .collect();
        if after.is_empty() {
            f64::NAN
        } else {
            rms(&after)
        }
    }
}

/// What the tracking loop needs of a stage beyond [`Stage`]: a depth filter and a focus
/// lock to send measurements to. On a zfocus controller ([`SerialStage`]) they run in the
/// controller, over the link; on vendor controllers
/// ([`crate::composite::CompositeStage`]) they run in the host, from the firmware's code.
pub trait TrackStage: Stage + FocusLockStage + StageSession {
    /// Lets `d` pass on the stage's clock.
    fn pause(&mut self, d: Duration) -> Result<(), StageError>;
    /// Sends one measurement of `kind` of the frame exposed at `frame_time_us`.
    fn measurement(
        &mut self,
        frame_time_us: u64,
        kind: MeasurementKind,
        value_um: f64,
        sigma_um: f64,
    ) -> Result<Result<(), Rejection>, StageError>;
    /// Retransmissions on the zfocus link so far (0 where there is none).
    fn retransmissions(&mut self) -> u64;
    /// Where the last request's time went on the zfocus link (`None` where there is none).
    fn link_timings(&mut self) -> Option<LinkTimings> {
        None
    }
    /// Where the filter and the lock run: `controller` or `host`.
    fn loop_location(&self) -> &'static str;
}

impl TrackStage for SerialStage {
    fn pause(&mut self, d: Duration) -> Result<(), StageError> {
        SerialStage::pause(self, d)
    }
    fn measurement(
        &mut self,
        frame_time_us: u64,
        kind: MeasurementKind,
        value_um: f64,
        sigma_um: f64,
    ) -> Result<Result<(), Rejection>, StageError> {
        self.send_measurement(frame_time_us, kind, value_um, sigma_um)
    }
    fn retransmissions(&mut self) -> u64 {
        u64::from(self.link().counters().retransmissions)
    }
    fn link_timings(&mut self) -> Option<LinkTimings> {
        Some(self.link().last_timings())
    }
    fn loop_location(&self) -> &'static str {
        "controller"
    }
}

impl TrackStage for crate::composite::CompositeStage {
    fn pause(&mut self, d: Duration) -> Result<(), StageError> {
        self.sleep(d)
    }
    fn measurement(
        &mut self,
        frame_time_us: u64,
        kind: MeasurementKind,
        value_um: f64,
        sigma_um: f64,
    ) -> Result<Result<(), Rejection>, StageError> {
        crate::composite::CompositeStage::measurement(self, frame_time_us, kind, value_um, sigma_um)
    }
    fn retransmissions(&mut self) -> u64 {
        0
    }
    fn loop_location(&self) -> &'static str {
        crate::composite::CompositeStage::loop_location(self)
    }
}

/// Tracks `o.frames` frames of `camera` through `est` into the controller behind
/// `stage`. With a lock target, engages the lock first and releases it at the end; on
/// an error, whatever motion this session started is stopped
/// ([`SerialStage::stop_started`]) before the error is returned.
pub fn track<S: TrackStage, C: Camera + ?Sized>(
    stage: &mut S,
    camera: &mut C,
    est: &mut HybridEstimator,
    o: &TrackOptions,
) -> Result<TrackRun, TrackError> {
    track_with(stage, camera, est, o, |_| {})
}

/// [`track`], handing each frame's step to `each` as it is made (the latency report
/// reads the simulated controller's stage times there, between frames).
pub fn track_with<S: TrackStage, C: Camera + ?Sized>(
    stage: &mut S,
    camera: &mut C,
    est: &mut HybridEstimator,
    o: &TrackOptions,
    each: impl FnMut(&TrackStep),
) -> Result<TrackRun, TrackError> {
    match run(stage, camera, est, o, each) {
        Err(error) => match stage.stop_started() {
            crate::stage::StopReport::NothingStarted => Err(error),
            stop => Err(TrackError::Stopped {
                error: Box::new(error),
                stop,
            }),
        },
        ok => ok,
    }
}

/// The tracking loop one frame at a time: what [`track`] carries from frame to frame,
/// for a caller that runs its own loop (the service, `zfocus serve`) and interleaves
/// other work between frames.
#[derive(Debug, Clone)]
pub struct Tracker {
    kind: Estimator,
    latency: Duration,
    prev_time_us: Option<u64>,
    last_phase: LockPhase,
    handovers_before: Option<u32>,
    rejected_run: usize,
    /// Frames stepped.
    pub frames: usize,
    /// Frames until the lock first reported Locked (1-based), if it did.
    pub frames_to_lock: Option<usize>,
    /// Times the lock went to Lost.
    pub lock_losses: usize,
    /// Why, each time.
    pub lost_reasons: Vec<&'static str>,
    /// The longest run of consecutive frames the filter's gate rejected.
    pub longest_rejection_run: usize,
    /// Status exchanges that renewed the camera's clock mapping.
    pub clock_exchanges: usize,
    /// Frames after which the lock was Saturated.
    pub saturated_frames: usize,
    /// Times the lock entered Saturated.
    pub saturations: usize,
    /// Frames after the lock first locked whose phase was not Locked.
    pub frames_out_of_lock: usize,
}

/// One frame of a [`Tracker`].
#[derive(Debug, Clone)]
pub struct TrackStep {
    /// The frame (pixels and, on a simulated camera, its truth).
    pub frame: Frame,
    /// Its estimates.
    pub estimate: FrameEstimate,
    /// Its row of the run.
    pub row: TrackRow,
    /// The controller's focus state after the frame's measurements.
    pub focus: FocusState,
    /// Where the frame's time went on the host's wall clock.
    pub timings: FrameTimings,
}

impl Tracker {
    /// A tracker sending `kind`'s measurements, letting `latency` pass on the stage's
    /// clock between each estimate and its measurement ([`TrackOptions::latency`]).
    pub fn new(kind: Estimator, latency: Duration) -> Tracker {
        Tracker {
            kind,
            latency,
            prev_time_us: None,
            last_phase: LockPhase::Idle,
            handovers_before: None,
            rejected_run: 0,
            frames: 0,
            frames_to_lock: None,
            lock_losses: 0,
            lost_reasons: Vec::new(),
            longest_rejection_run: 0,
            clock_exchanges: 0,
            saturated_frames: 0,
            saturations: 0,
            frames_out_of_lock: 0,
        }
    }

    /// The estimator whose measurements go out.
    pub fn estimator(&self) -> Estimator {
        self.kind
    }

    /// Forgets the lock's history (the next Locked counts as the first), e.g. when the
    /// lock is engaged anew.
    pub fn lock_engaged(&mut self) {
        self.frames_to_lock = None;
        self.last_phase = LockPhase::Idle;
    }

    /// Captures one frame of `camera`, estimates its depth with `est`, sends the
    /// measurements to the controller behind `stage` stamped with the frame's exposure
    /// time, and reads the controller's focus state back.
    pub fn step<S: TrackStage, C: Camera + ?Sized>(
        &mut self,
        stage: &mut S,
        camera: &mut C,
        est: &mut HybridEstimator,
    ) -> Result<TrackStep, TrackError> {
        let kind = self.kind;
        let frame = camera.capture()?;
        let available = std::time::Instant::now();
        let truth = frame.truth;
        let e = est.estimate(&frame)?;
        let pausing = std::time::Instant::now();
        stage.pause(self.latency)?;
        let paused = pausing.elapsed();
        let frame_time_us = camera
            .controller_time_us(&frame)
            .ok_or(TrackError::NoControllerTime)?;
        let mut status = "none";
        let mut raw_sigma = f64::NAN;
        let mut timings = FrameTimings {
            frame_time_us,
            estimate: est.last_timings(),
            paused,
            ..FrameTimings::default()
        };
        for m in e.measurements(kind) {
            let wire = match (m.kind, self.prev_time_us) {
                (Kind::Absolute, _) => {
                    raw_sigma = m.sigma_um;
                    MeasurementKind::Absolute
                }
                (Kind::Increment, Some(from)) => MeasurementKind::Increment {
                    from_frame_time_us: from,
                },
                (Kind::Increment, None) => continue,
            };
            let s = match stage.measurement(frame_time_us, wire, m.value_um, m.sigma_um)? {
                Ok(()) => "fused",
                Err(why) => why.name(),
            };
            timings.measurements += 1;
            if let Some(l) = stage.link_timings() {
                let sum = timings.link.get_or_insert_with(LinkTimings::default);
                sum.encode += l.encode;
                sum.send += l.send;
                sum.wait += l.wait;
                sum.decode += l.decode;
            }
            // One status per frame: the first rejection, else fused.
            if status == "none" || status == "fused" {
                status = s;
            }
        }
        // Fused, but sent as a depth the GPR could not vouch for (issue 16).
        if status == "fused" && kind == Estimator::Gpr && e.gpr_in_range == Some(false) {
            status = OUT_OF_RANGE;
        }
        timings.acked = available.elapsed().saturating_sub(paused);
        let latency_s = camera
            .since_exposure(&frame)
            .map_or(f64::NAN, |d| d.as_secs_f64());
        self.prev_time_us = Some(frame_time_us);
        let fs = stage.focus_state()?;
        let fused = fs.filter_time_us.map(|_| f64::from(fs.defocus_nm) / 1000.0);
        let fused_sigma = fs
            .filter_time_us
            .map(|_| f64::from(fs.covariance[0].max(0.0)).sqrt() / 1000.0);
        self.frames += 1;
        if fs.lock == LockPhase::Locked && self.frames_to_lock.is_none() {
            self.frames_to_lock = Some(self.frames);
        }
        if fs.lock == LockPhase::Lost && self.last_phase != LockPhase::Lost {
            self.lock_losses += 1;
            self.lost_reasons
                .push(fs.lost_reason.map_or("unknown", |r| r.name()));
        }
        if self.frames_to_lock.is_some() && fs.lock != LockPhase::Locked {
            self.frames_out_of_lock += 1;
        }
        if fs.lock == LockPhase::Saturated {
            self.saturated_frames += 1;
            if self.last_phase != LockPhase::Saturated {
                self.saturations += 1;
            }
        }
        let handovers = fs
            .handovers
            .saturating_sub(*self.handovers_before.get_or_insert(fs.handovers));
        if status == "outlier" {
            self.rejected_run += 1;
            self.longest_rejection_run = self.longest_rejection_run.max(self.rejected_run);
        } else {
            self.rejected_run = 0;
        }
        self.last_phase = fs.lock;
        // After the frame's measurement went out, so it adds nothing to its latency.
        self.clock_exchanges += camera.keep_in_sync(stage)?;
        let stage_um = truth.and_then(|t| t.stage_z_um);
        let row = TrackRow {
            frame: frame.index,
            time_s: frame.timestamp_s,
            truth_um: truth.map_or(f64::NAN, |t| t.defocus_um),
            raw_um: e.raw_um(kind).unwrap_or(f64::NAN),
            raw_sigma_um: raw_sigma,
            fused_um: fused,
            fused_sigma_um: fused_sigma,
            piezo_um: stage_um.unwrap_or(f64::NAN),
            manipulator_um: truth.and_then(|t| t.manipulator_um).unwrap_or(f64::NAN),
            handovers,
            status,
            lock: crate::autofocus::lock::phase_name(fs.lock),
            latency_s,
            settled_um: fused,
        };
        Ok(TrackStep {
            frame,
            estimate: e,
            row,
            focus: fs,
            timings,
        })
    }
}

/// [`TrackRow::status`] of a frame whose GPR depth lay outside its model's calibration and
/// went to the filter as a measurement it could not trust.
pub const OUT_OF_RANGE: &str = "out_of_range";

/// Fills each row's [`TrackRow::settled_um`] ([`crate::replay::settle`]); returns the
/// frames settled at their measurement.
pub fn settle_rows(rows: &mut [TrackRow]) -> usize {
    let verdicts: Vec<crate::replay::Verdict> = rows
        .iter()
        .map(|r| crate::replay::Verdict {
            raw_um: r.raw_um,
            estimate_um: r.fused_um,
            undecided: r.status == "outlier" || r.status == OUT_OF_RANGE,
        })
        .collect();
    let (settled, reversed) = crate::replay::settle(&verdicts);
    for (r, s) in rows.iter_mut().zip(settled) {
        r.settled_um = s;
    }
    reversed
}

fn run<S: TrackStage, C: Camera + ?Sized>(
    stage: &mut S,
    camera: &mut C,
    est: &mut HybridEstimator,
    o: &TrackOptions,
    mut each: impl FnMut(&TrackStep),
) -> Result<TrackRun, TrackError> {
    let retries_before = stage.retransmissions();
    if let Some(target) = o.lock_target_um {
        stage.focus_lock(true, target)?;
    }
    let mut tracker = Tracker::new(o.estimator, o.latency);
    let mut rows = Vec::with_capacity(o.frames);
    let mut run = Vec::with_capacity(if o.keep_estimates { o.frames } else { 0 });
    for _ in 0..o.frames {
        let step = tracker.step(stage, camera, est)?;
        each(&step);
        if o.keep_estimates {
            run.push(RunFrame {
                time_s: step.row.time_s,
                stage_um: step.row.piezo_um,
                estimate: step.estimate,
            });
        }
        rows.push(step.row);
    }
    let reversed = settle_rows(&mut rows);
    let final_state = stage.focus_state()?;
    if o.lock_target_um.is_some() {
        stage.focus_lock(false, 0.0)?;
    }
    let retries = stage.retransmissions().saturating_sub(retries_before);
    Ok(TrackRun {
        rows,
        run,
        frames_to_lock: tracker.frames_to_lock,
        lock_losses: tracker.lock_losses,
        lost_reasons: tracker.lost_reasons,
        longest_rejection_run: tracker.longest_rejection_run,
        reversed,
        final_state,
        clock_exchanges: tracker.clock_exchanges,
        retries,
        saturated_frames: tracker.saturated_frames,
        saturations: tracker.saturations,
        frames_out_of_lock: tracker.frames_out_of_lock,
    })
}
