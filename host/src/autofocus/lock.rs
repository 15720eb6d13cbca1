//! `lock`: hands the piezo to the controller's focus lock. Each frame's GPR defocus
//! goes to the controller as a measurement stamped with its exposure time; the
//! controller's filter fuses it and its lock moves the piezo. The run ends when the
//! lock reports `Locked`, and releases the lock (the piezo holds where it is).

use serde::Serialize;
use serde_json::json;
use zfocus_protocol::LockPhase;

use super::{AutofocusError, Camera, FocusLockStage, Focuser, Outcome};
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
}

impl Default for LockOptions {
    /// In focus, at most 100 frames, released at the end.
    fn default() -> Self {
        LockOptions {
            target_um: 0.0,
            max_frames: 100,
            keep_engaged: false,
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
    f.stage_mut().focus_lock(true, o.target_um)?;
    let mut phase = LockPhase::Acquiring;
    let mut rejected = 0usize;
    let result = (|| {
        while f.frames() < o.max_frames {
            let obs = f.observe()?;
            let t_us = obs.controller_time_us.ok_or(AutofocusError::NoFrameTime)?;
            let (d, sigma) = (
                obs.step.estimate_um.ok_or(AutofocusError::NoModel(NAME))?,
                obs.step.sigma_um.unwrap_or(0.0),
            );
            if f.stage_mut().send_depth(t_us, d, sigma)?.is_err() {
                rejected += 1;
            }
            phase = f.stage_mut().focus_state()?.lock;
            f.sync_target()?;
            if phase == LockPhase::Locked {
                break;
            }
        }
        Ok::<(), AutofocusError>(())
    })();
    if !o.keep_engaged {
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
        json!({"phase": phase_name(phase), "rejected": rejected, "target_um": o.target_um}),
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
            // phase shows it; the run goes on.
            let _ = f.stage_mut().send_depth(t_us, d, sigma)?;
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
