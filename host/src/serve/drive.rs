//! What every frame loop of the service shares: the pacing (frames at the rate asked for,
//! one job at a time between them), the jobs that are the same on every rig (status,
//! info, move, stop), the achieved frame rate, the events, and the way out (the lock
//! released, what this session started stopped).

use std::sync::atomic::Ordering;
use std::sync::mpsc::{Receiver, RecvTimeoutError};
use std::time::{Duration, Instant};

use serde_json::json;
use zfocus_protocol::{AxisSelect, Event, LockPhase};

use super::{ApiError, EventMessage, Job, JobResult, Shared};
use crate::stage::{SerialStage, Stage as _};
use crate::stage_json::{info_json, status_json};

/// The channel the server hands jobs to a loop on.
pub type Jobs = Receiver<(Job, tokio::sync::oneshot::Sender<JobResult>)>;

/// One kind of frame loop: what it does each frame and with each job.
pub trait Work {
    /// The link to the controller.
    fn stage(&mut self) -> &mut SerialStage;
    /// One frame: capture, estimate, publish its telemetry. An `Err` ends the loop.
    fn frame(&mut self, shared: &Shared) -> Result<(), String>;
    /// Runs `job` (the events are published by [`drive`]).
    fn job(&mut self, job: Job, shared: &Shared) -> JobResult;
}

/// Runs `work` until the service ends (a signal, [`Shared::ending`], or the server gone):
/// frames at `fps`, jobs between them. On the way out it releases the lock and stops
/// whatever this session started, and says so in the log; the log's last line.
pub fn drive<W: Work>(work: &mut W, fps: f64, shared: &Shared, jobs: Jobs) -> String {
    work.stage().set_cancel(shared.cancel.clone());
    let period = Duration::from_secs_f64(1.0 / fps);
    let mut next = Instant::now();
    let why = 'outer: loop {
        if let Some(signal) = crate::interrupt::requested() {
            break format!("{} received", crate::interrupt::signal_name(signal));
        }
        if shared.is_ending() {
            break "the service was asked to end".to_owned();
        }
        // Jobs until the next frame is due (at least one look, even when late).
        loop {
            let wait = next.saturating_duration_since(Instant::now());
            match jobs.recv_timeout(wait) {
                Ok((job, reply)) => {
                    let name = job.name();
                    let answer = work.job(job, shared);
                    let event = match &answer {
                        Ok(_) => EventMessage::new(None, "JobDone", name),
                        Err(e) => {
                            EventMessage::new(None, "JobFailed", format!("{name}: {}", e.error))
                        }
                    };
                    publish_event(shared, event);
                    let _ = reply.send(answer);
                }
                Err(RecvTimeoutError::Timeout) => break,
                Err(RecvTimeoutError::Disconnected) => break 'outer "the server closed".into(),
            }
            if wait.is_zero() {
                break;
            }
        }
        next += period;
        let now = Instant::now();
        if next + period < now {
            // Behind (a long job, a slow frame): start the frame clock again rather
            // than burst.
            next = now;
        }
        if let Err(why) = work.frame(shared) {
            break why;
        }
    };
    shared.cancel.store(false, Ordering::SeqCst);
    let report = work.stage().stop_started();
    let line = format!("frame loop ended ({why}): {report}");
    publish_event(
        shared,
        EventMessage::new(None, "ServiceEnding", line.clone()),
    );
    line
}

/// The jobs every rig answers the same way: status, info, a move, a stop (every axis, the
/// lock released). A status carries `lock_target_um` while the lock is engaged, and
/// `frames`. `None` for any other job.
pub fn common_job(
    stage: &mut SerialStage,
    job: &Job,
    shared: &Shared,
    lock_target_um: Option<f64>,
    frames: usize,
) -> Option<JobResult> {
    let run = || -> JobResult {
        match *job {
            Job::Status => status(stage, lock_target_um, frames),
            Job::Info => Ok(info_json(&stage.info()?)),
            Job::Move { axis, to_um, by_um } => {
                match (to_um, by_um) {
                    (Some(to), None) => stage.move_to(axis, to)?,
                    (None, Some(by)) => stage.move_by(axis, by)?,
                    _ => return Err(ApiError::bad_request("give exactly one of to_um and by_um")),
                }
                status(stage, lock_target_um, frames)
            }
            Job::Stop => {
                // Whatever was running has ended by now; the stop itself must go out.
                shared.cancel.store(false, Ordering::SeqCst);
                let released = stage.focus_lock(false, 0.0);
                stage.stop(AxisSelect::All)?;
                released?;
                let status = stage
                    .wait_settled(AxisSelect::All, 5.0)
                    .map_err(ApiError::from)?;
                Ok(json!({"stopped": true, "status": status_json(&status)}))
            }
            _ => unreachable!("only the common jobs"),
        }
    };
    matches!(job, Job::Status | Job::Info | Job::Move { .. } | Job::Stop).then(run)
}

/// The rig's status as `stage status --json` gives it, with the lock's phase by name,
/// its target while engaged, the fused defocus, why the lock was lost, and `frames`.
pub fn status(stage: &mut SerialStage, lock_target_um: Option<f64>, frames: usize) -> JobResult {
    let status = stage.status()?;
    let fs = stage.focus_state()?;
    let mut v = serde_json::to_value(status_json(&status))
        .map_err(|e| ApiError::unavailable(e.to_string()))?;
    if let serde_json::Value::Object(m) = &mut v {
        m.insert("lock".into(), json!(lock_name(fs.lock)));
        m.insert(
            "lock_target_um".into(),
            json!(lock_target_um.filter(|_| fs.lock != LockPhase::Idle)),
        );
        m.insert(
            "fused_um".into(),
            json!(fs.filter_time_us.map(|_| f64::from(fs.defocus_nm) / 1000.0)),
        );
        m.insert(
            "lost_reason".into(),
            json!(fs.lost_reason.map(|r| r.name())),
        );
        m.insert("frames".into(), json!(frames));
    }
    Ok(v)
}

/// The frame rate a loop achieves: an exponential mean of the interval between frame
/// starts over about 20 frames.
#[derive(Debug, Clone, Copy, Default)]
pub struct FrameRate {
    last: Option<Instant>,
    mean_interval_s: Option<f64>,
}

impl FrameRate {
    /// A frame started at `now`.
    pub fn tick(&mut self, now: Instant) {
        if let Some(last) = self.last.replace(now) {
            let dt = now.duration_since(last).as_secs_f64();
            self.mean_interval_s = Some(match self.mean_interval_s {
                Some(m) => m + (dt - m) / 20.0,
                None => dt,
            });
        }
    }

    /// Frames per second (none before the second frame).
    pub fn fps(&self) -> Option<f64> {
        self.mean_interval_s
            .filter(|&dt| dt > 0.0)
            .map(|dt| 1.0 / dt)
    }
}

/// The lock phase's name as the API gives it ("Locked").
pub fn lock_name(p: LockPhase) -> &'static str {
    match p {
        LockPhase::Idle => "Idle",
        LockPhase::Acquiring => "Acquiring",
        LockPhase::Locked => "Locked",
        LockPhase::Lost => "Lost",
        LockPhase::Saturated => "Saturated",
    }
}

/// An event's variant name ("FocusLost").
fn event_name(e: &Event) -> String {
    let debug = format!("{e:?}");
    debug
        .split(|c: char| !c.is_ascii_alphanumeric())
        .next()
        .unwrap_or("Event")
        .to_owned()
}

/// Publishes the controller's events that arrived with the last exchanges.
pub fn publish_stage_events(stage: &mut SerialStage, shared: &Shared, t_s: Option<f64>) {
    for e in stage.take_events() {
        publish_event(
            shared,
            EventMessage::new(t_s, event_name(&e), format!("{e:?}")),
        );
    }
}

/// Sends `e` to every viewer, and logs it on stderr (all but a job's plain success).
pub fn publish_event(shared: &Shared, e: EventMessage) {
    if e.event != "JobDone" {
        eprintln!("event {}: {}", e.event, e.detail);
    }
    if let Ok(text) = serde_json::to_string(&e) {
        let _ = shared.telemetry.send(text.into());
    }
}

/// Publishes `t` (a frame's telemetry) to every viewer.
pub fn publish_frame<T: serde::Serialize>(shared: &Shared, t: &T) {
    if let Ok(text) = serde_json::to_string(t) {
        let _ = shared.telemetry.send(text.into());
    }
}

/// Milliseconds since the Unix epoch on this host's clock.
pub fn unix_ms() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64() * 1e3)
}

/// Publishes `frame` as the newest live frame, if a viewer asked for live frames.
pub fn publish_live(shared: &Shared, frame: &crate::frames::Frame) {
    if shared.live.receiver_count() > 0 {
        shared
            .live
            .send_replace(Some(std::sync::Arc::new(super::LiveFrame::of(
                frame,
                super::LIVE_FRAME_MAX_PX,
            ))));
    }
}

/// Failed frames in a row: reported as `FrameFailed` events (the first, then every
/// `every`-th), and the loop's end after `max`.
#[derive(Debug, Clone, Copy)]
pub struct Failures {
    count: usize,
    max: usize,
    every: usize,
}

impl Failures {
    /// At most `max` failed frames in a row, an event every `every`.
    pub fn new(max: usize, every: usize) -> Failures {
        Failures {
            count: 0,
            max,
            every: every.max(1),
        }
    }

    /// A frame went through.
    pub fn ok(&mut self) {
        self.count = 0;
    }

    /// A frame failed with `e`: the event when due, the stage's events, and `Err` (the
    /// loop's end) once `max` failed in a row. A frame interrupted by a signal is not
    /// counted (the loop ends at its next look).
    pub fn failed(
        &mut self,
        e: &str,
        stage: &mut SerialStage,
        shared: &Shared,
    ) -> Result<(), String> {
        if crate::interrupt::requested().is_some() {
            // A frame cut short by Ctrl-C or SIGTERM did not fail: the loop ends next.
            return Ok(());
        }
        self.count += 1;
        if self.count == 1 || self.count % self.every == 0 {
            publish_event(
                shared,
                EventMessage::new(
                    None,
                    "FrameFailed",
                    format!("{e} ({} in a row)", self.count),
                ),
            );
        }
        publish_stage_events(stage, shared, None);
        if self.count >= self.max {
            Err(format!(
                "{} frames failed in a row; the last: {e}",
                self.max
            ))
        } else {
            Ok(())
        }
    }
}
