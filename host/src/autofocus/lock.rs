//! `lock`: hands the piezo to the controller's focus lock. Each frame's GPR defocus
//! goes to the controller as a measurement stamped with its exposure time; the
//! controller's filter fuses it and its lock moves the piezo. The run ends when the
//! lock reports `Locked`, and releases the lock (the piezo holds where it is).
//!
//! The lock only ever hears estimates the depth model can vouch for (issue 16): a start
//! outside the model's calibration first runs the widening search
//! ([`Focuser::search_for_range`]) and engages the lock only once a frame is in range; an
//! in-range frame farther than half the model's reach from the target is first cancelled
//! by one move (the model is least sure near the edge of its calibration); an
//! out-of-range frame during the run is not sent, and [`LockOptions::max_blind_frames`]
//! of them in a row stop the run (the lock released, the piezo holding) and report that it
//! lost sight. A lock the controller declares lost (too much travel, silence, outliers)
//! ends the run at once with the controller's reason.

use serde::Serialize;
use serde_json::json;
use zfocus_protocol::LockPhase;

use super::{AutofocusError, FocusLockStage, Focuser, Outcome};
use crate::camera::Camera;
use crate::stage::Stage;

/// The strategy's name.
pub const NAME: &str = "lock";

/// Options of `lock`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LockOptions {
    /// The defocus the lock holds, um.
    pub target_um: f64,
    /// Most frames before giving up.
    pub max_frames: usize,
    /// Keep the lock engaged at the end (a host that goes on feeding it frames).
    pub keep_engaged: bool,
    /// Consecutive frames outside the model's calibration after which the run stops.
    pub max_blind_frames: usize,
}

impl Default for LockOptions {
    /// In focus, at most 100 frames, released at the end, 5 blind frames.
    fn default() -> Self {
        LockOptions {
            target_um: 0.0,
            max_frames: 100,
            keep_engaged: false,
            max_blind_frames: 5,
        }
    }
}

/// The lock's phase as a word.
pub fn phase_name(p: LockPhase) -> &'static str {
    match p {
        LockPhase::Idle => "idle",
        LockPhase::Acquiring => "acquiring",
        LockPhase::Locked => "locked",
        LockPhase::Lost => "lost",
        LockPhase::Saturated => "saturated",
    }
}

/// Runs `lock` from the present position.
pub fn run<S: Stage + FocusLockStage + ?Sized, C: Camera + ?Sized>(
    mut f: Focuser<'_, S, C>,
    o: &LockOptions,
) -> Result<Outcome, AutofocusError> {
    f.estimator(NAME)?;
    if !o.target_um.is_finite() {
        return Err(AutofocusError::BadOption {
            name: "lock target_um",
            value: o.target_um,
            need: "a finite defocus",
        });
    }
    f.set_goal_um(o.target_um);
    // Engage only once the model can see: a first frame out of range searches first.
    let first = f.observe()?;
    let first = if first.step.in_range == Some(true) {
        Some(first)
    } else {
        f.search_for_range(f.position_um())?
    };
    let Some(mut first) = first else {
        return f.finish(
            NAME,
            false,
            json!({"phase": "idle", "rejected": 0, "target_um": o.target_um}),
        );
    };
    // Near the edge of its calibration the model is least sure and most biased (from a
    // start just beyond it, it reads the edge): engage from the well-calibrated half,
    // with one move by the estimate when the first in-range frame is farther out.
    let mut centring_moves = 0;
    let half_reach = 0.5 * f.estimator(NAME)?.reach_um();
    while centring_moves < 3 {
        let d = first
            .step
            .estimate_um
            .ok_or(AutofocusError::NoModel(NAME))?
            - o.target_um;
        if d.abs() <= half_reach {
            break;
        }
        f.move_to(f.position_um() - d)?;
        centring_moves += 1;
        first = f.observe()?;
        if first.step.in_range != Some(true) {
            f.set_blind(super::Blind::LostSight { frames: 1 });
            return f.finish(
                NAME,
                false,
                json!({"phase": "idle", "rejected": 0, "centring_moves": centring_moves,
                       "target_um": o.target_um}),
            );
        }
    }
    f.stage_mut().focus_lock(true, o.target_um)?;
    let mut phase = LockPhase::Acquiring;
    let mut lost_reason = None;
    let mut rejected = 0usize;
    let mut withheld = 0usize;
    let mut blind_in_row = 0usize;
    let mut pending = Some(first);
    let result = (|| {
        while f.frames() < o.max_frames || pending.is_some() {
            let obs = match pending.take() {
                Some(obs) => obs,
                None => f.observe()?,
            };
            let t_us = obs.controller_time_us.ok_or(AutofocusError::NoFrameTime)?;
            let (d, sigma) = (
                obs.step.estimate_um.ok_or(AutofocusError::NoModel(NAME))?,
                obs.step.sigma_um.unwrap_or(0.0),
            );
            if obs.step.in_range == Some(true) {
                blind_in_row = 0;
                if f.stage_mut().send_depth(t_us, d, sigma)?.is_err() {
                    rejected += 1;
                }
            } else {
                withheld += 1;
                blind_in_row += 1;
                if blind_in_row >= o.max_blind_frames {
                    f.set_blind(super::Blind::LostSight {
                        frames: blind_in_row,
                    });
                    break;
                }
            }
            let state = f.stage_mut().focus_state()?;
            phase = state.lock;
            lost_reason = state.lost_reason;
            f.sync_target()?;
            if phase == LockPhase::Locked || phase == LockPhase::Lost {
                break;
            }
        }
        Ok::<(), AutofocusError>(())
    })();
    if !o.keep_engaged || phase == LockPhase::Lost {
        // Release even after an error, so the lock does not outlive the run.
        let released = f.stage_mut().focus_lock(false, 0.0);
        result?;
        released?;
    } else {
        result?;
    }
    f.finish(
        NAME,
        phase == LockPhase::Locked,
        json!({"phase": phase_name(phase), "lost_reason": lost_reason.map(|r| r.name()),
               "rejected": rejected, "withheld_out_of_range": withheld,
               "centring_moves": centring_moves,
               "target_um": o.target_um}),
    )
}

/// One frame of [`hold`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct HoldRow {
    /// Frame number, from 0.
    pub frame: usize,
    /// Exposure time since the hold began, s (controller clock).
    pub time_s: f64,
    /// The GPR's defocus, um.
    pub estimate_um: f64,
    /// Its sigma, um.
    pub sigma_um: f64,
    /// True defocus at exposure, um, where the camera knows it.
    pub true_defocus_um: Option<f64>,
    /// The piezo's commanded position after the frame, um.
    pub piezo_um: f64,
    /// The lock's phase after the frame.
    pub phase: &'static str,
}

/// Keeps the focus lock engaged for `frames` frames, feeding it one GPR depth per frame
/// (a moving or drifting object), then releases it; every frame's row.
pub fn hold<S: Stage + FocusLockStage + ?Sized, C: Camera + ?Sized>(
    mut f: Focuser<'_, S, C>,
    target_um: f64,
    frames: usize,
) -> Result<Vec<HoldRow>, AutofocusError> {
    f.estimator(NAME)?;
    f.stage_mut().focus_lock(true, target_um)?;
    let mut rows = Vec::with_capacity(frames);
    let mut t0_us = None;
    let result = (|| {
        for frame in 0..frames {
            let obs = f.observe()?;
            let t_us = obs.controller_time_us.ok_or(AutofocusError::NoFrameTime)?;
            let (d, sigma) = (
                obs.step.estimate_um.ok_or(AutofocusError::NoModel(NAME))?,
                obs.step.sigma_um.unwrap_or(0.0),
            );
            // A rejected measurement (the filter's gate) is part of the record: its
            // phase shows it; the run goes on. An estimate outside the model's
            // calibration is not sent at all (issue 16).
            if obs.step.in_range == Some(true) {
                let _ = f.stage_mut().send_depth(t_us, d, sigma)?;
            }
            let phase = f.stage_mut().focus_state()?.lock;
            f.sync_target()?;
            let t0 = *t0_us.get_or_insert(t_us);
            rows.push(HoldRow {
                frame,
                time_s: t_us.saturating_sub(t0) as f64 / 1e6,
                estimate_um: d,
                sigma_um: sigma,
                true_defocus_um: obs.step.true_defocus_um,
                piezo_um: f.position_um(),
                phase: phase_name(phase),
            });
        }
        Ok::<(), AutofocusError>(())
    })();
    let released = f.stage_mut().focus_lock(false, 0.0);
    result?;
    released?;
    Ok(rows)
}
