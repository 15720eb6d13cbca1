//! `zfocus serve`: the rig as a long-running service, with an HTTP + WebSocket API on
//! loopback and a live operator view in the browser.
//!
//! One process owns the link and the camera, so a polling script and an acquisition
//! never fight over the port. Two threads:
//! - **the frame loop** ([`FrameLoop`], a thread of its own) owns the [`SerialStage`],
//!   the camera and the estimator. It runs [`crate::track::Tracker`] one frame at a
//!   time, at the frame rate asked for (capture -> focus measures -> GPR depth -> the
//!   measurement to the controller's filter -> the focus state back), publishes each
//!   frame's [`Telemetry`], and between frames runs one [`Job`] at a time (a move, the
//!   lock, an autofocus run, a stop), each with the library's own code.
//! - **the HTTP server** ([`http`], axum on a one-thread tokio runtime) validates every
//!   request, hands it to the loop and answers with the loop's result; its WebSocket
//!   streams the telemetry and the live frame.
//!
//! Control: any number of viewers may read; the first client that takes control
//! ([`Control`]) holds it until it releases it, its WebSocket closes, or it is silent
//! for [`CONTROL_LEASE`]; every request that acts on the rig must carry its key. A stop
//! is the exception: anyone may stop the rig.
//!
//! On a signal (Ctrl-C, SIGTERM) the loop releases the lock, stops what this session
//! started and ends; the server then closes. If the process dies instead, the
//! controller's watchdog stops the axes once the link falls silent.

pub mod drive;
pub mod http;
mod pipette;
mod rig_loop;

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde::Serialize;

pub use pipette::{PipetteLoop, PipetteTelemetry};
pub use rig_loop::{FrameLoop, LoopConfig};

/// How long a controlling client may stay silent (no request, no open WebSocket) before
/// its control lapses.
pub const CONTROL_LEASE: Duration = Duration::from_secs(30);

/// Frame rates the service runs at, frames/s.
pub const FPS_RANGE: std::ops::RangeInclusive<f64> = 1.0..=200.0;

/// Largest side of the live frame sent to viewers, px (the frame is block-averaged down
/// to at most this).
pub const LIVE_FRAME_MAX_PX: u32 = 256;

/// One frame's telemetry, as the WebSocket sends it (`"type": "frame"`).
#[derive(Debug, Clone, Serialize)]
pub struct Telemetry {
    /// Always "frame".
    #[serde(rename = "type")]
    pub kind: &'static str,
    /// The frame's index since the service started.
    pub frame: usize,
    /// Exposure time on the controller's clock, s.
    pub t_s: f64,
    /// Exposure time on this host's wall clock, ms since the Unix epoch (a viewer on the
    /// same machine computes its latency from it).
    pub exposed_unix_ms: f64,
    /// The estimator's depth, um.
    pub raw_um: Option<f64>,
    /// Its sigma, as sent to the filter, um.
    pub raw_sigma_um: Option<f64>,
    /// Whether the frame lay within the depth model's calibration.
    pub in_range: Option<bool>,
    /// The controller's fused defocus, um.
    pub fused_um: Option<f64>,
    /// Its standard deviation, um.
    pub fused_sigma_um: Option<f64>,
    /// The true defocus (simulated rig only), um.
    pub truth_um: Option<f64>,
    /// What the filter did with the frame: "fused", "none" or the rejection's name.
    pub status: &'static str,
    /// The lock's phase: "Idle", "Acquiring", "Locked", "Saturated" or "Lost".
    pub lock: &'static str,
    /// The lock's target defocus while it is engaged, um.
    pub target_um: Option<f64>,
    /// Fused defocus minus the target while the lock is engaged, um.
    pub residual_um: Option<f64>,
    /// Why the lock was lost, when it is.
    pub lost_reason: Option<&'static str>,
    /// The piezo's position at exposure, um.
    pub piezo_um: Option<f64>,
    /// The manipulator's position at exposure, um.
    pub manipulator_um: Option<f64>,
    /// The Laplacian-variance focus score of the frame (the autofocus searches' score).
    pub score: f64,
    /// The frame's values of the depth model's focus measures, by name (the curve of
    /// `GET /api/model/curve` is over the same measures).
    pub measures: std::collections::BTreeMap<&'static str, f64>,
    /// The frame loop's own time for this frame, ms (capture to telemetry).
    pub loop_ms: f64,
    /// The frame rate the loop achieves, frames/s (over about the last 20 frames).
    pub fps: Option<f64>,
    /// On a pipette: the classifier's confidence and the tip (`raw_um` is then the
    /// classifier's depth).
    pub pipette: Option<PipetteTelemetry>,
}

/// Something that happened on the rig, as the WebSocket sends it (`"type": "event"`).
#[derive(Debug, Clone, Serialize)]
pub struct EventMessage {
    /// Always "event".
    #[serde(rename = "type")]
    pub kind: &'static str,
    /// Controller time, s (when known).
    pub t_s: Option<f64>,
    /// The event's name, e.g. "FocusLost", "Fault", "JobDone", "JobFailed".
    pub event: String,
    /// Its details.
    pub detail: String,
}

impl EventMessage {
    /// An event named `event`.
    pub fn new(t_s: Option<f64>, event: impl Into<String>, detail: impl Into<String>) -> Self {
        EventMessage {
            kind: "event",
            t_s,
            event: event.into(),
            detail: detail.into(),
        }
    }
}

/// The live frame, block-averaged to at most [`LIVE_FRAME_MAX_PX`] a side, 8 bits.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LiveFrame {
    /// The frame's index.
    pub frame: usize,
    /// Width, px.
    pub width: u16,
    /// Height, px.
    pub height: u16,
    /// Row-major 8-bit pixels.
    pub pixels: Vec<u8>,
}

impl LiveFrame {
    /// The binary WebSocket message: `"ZF"`, width and height (u16, little-endian), the
    /// frame index (u32, little-endian), then the pixels row by row.
    pub fn to_message(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(10 + self.pixels.len());
        out.extend_from_slice(b"ZF");
        out.extend_from_slice(&self.width.to_le_bytes());
        out.extend_from_slice(&self.height.to_le_bytes());
        out.extend_from_slice(&(self.frame as u32).to_le_bytes());
        out.extend_from_slice(&self.pixels);
        out
    }

    /// Block-averages `frame` to at most `max_px` a side, scaled to 8 bits (one pass
    /// over the rows of the pixel buffer).
    pub fn of(frame: &crate::frames::Frame, max_px: u32) -> LiveFrame {
        use crate::frames::Pixels;
        let (w, h) = (frame.width_px as usize, frame.height_px as usize);
        let block = w.max(h).div_ceil(max_px.max(1) as usize).max(1);
        let (ow, oh) = (w / block, h / block);
        let shift = u32::from(frame.bit_depth.clamp(8, 16)) - 8;
        let mut sums = vec![0u32; ow * oh];
        match &frame.pixels {
            Pixels::Gray8(p) if block == 1 && p.len() == w * h => {
                return LiveFrame {
                    frame: frame.index,
                    width: ow as u16,
                    height: oh as u16,
                    pixels: p.clone(),
                };
            }
            pixels => {
                for y in 0..oh * block {
                    let row = &mut sums[(y / block) * ow..(y / block + 1) * ow];
                    for x in 0..ow * block {
                        let v = match pixels {
                            Pixels::Gray8(p) => p.get(y * w + x).map_or(0, |&v| u32::from(v)),
                            Pixels::Gray16(p) => p.get(y * w + x).map_or(0, |&v| u32::from(v)),
                        };
                        row[x / block] += v;
                    }
                }
            }
        }
        let n = (block * block) as u32;
        LiveFrame {
            frame: frame.index,
            width: ow as u16,
            height: oh as u16,
            pixels: sums
                .into_iter()
                .map(|s| ((s / n) >> shift).min(255) as u8)
                .collect(),
        }
    }
}

/// Why a request was refused or failed: an HTTP status and the reason, as the command
/// line would give it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct ApiError {
    /// The HTTP status.
    #[serde(skip)]
    pub status: u16,
    /// The reason.
    pub error: String,
}

impl ApiError {
    /// 400: the request itself is wrong.
    pub fn bad_request(why: impl Into<String>) -> ApiError {
        ApiError {
            status: 400,
            error: why.into(),
        }
    }

    /// 409: the request conflicts with the rig's state (busy, controlled by another).
    pub fn conflict(why: impl Into<String>) -> ApiError {
        ApiError {
            status: 409,
            error: why.into(),
        }
    }

    /// 422: the controller (or the library's checks) refused it.
    pub fn refused(why: impl Into<String>) -> ApiError {
        ApiError {
            status: 422,
            error: why.into(),
        }
    }

    /// 503: the rig cannot be reached, or the service is stopping.
    pub fn unavailable(why: impl Into<String>) -> ApiError {
        ApiError {
            status: 503,
            error: why.into(),
        }
    }
}

impl From<crate::StageError> for ApiError {
    fn from(e: crate::StageError) -> ApiError {
        use crate::StageError as E;
        match e {
            E::Refused { .. } | E::Value(_) | E::NoSuchAxis { .. } | E::NotSettled { .. } => {
                ApiError::refused(e.to_string())
            }
            E::Interrupted { .. } => ApiError::conflict(e.to_string()),
            _ => ApiError::unavailable(e.to_string()),
        }
    }
}

/// Who controls the rig: the first client to take control holds it until it releases
/// it, its WebSocket closes, or it stays silent for [`CONTROL_LEASE`].
#[derive(Debug, Default)]
pub struct Control {
    holder: Mutex<Option<Holder>>,
}

#[derive(Debug, Clone)]
struct Holder {
    key: String,
    name: String,
    last_seen: Instant,
    sockets: usize,
}

impl Control {
    /// Takes control for a client called `name`; the key to send with every request.
    pub fn take(&self, name: &str) -> Result<String, ApiError> {
        let mut h = self.holder.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(current) = h.as_ref() {
            if !current.lapsed() {
                return Err(ApiError::conflict(format!(
                    "control is held by {:?}; it must release it (or close its connection) first",
                    current.name
                )));
            }
        }
        let key = new_key();
        *h = Some(Holder {
            key: key.clone(),
            name: name.to_owned(),
            last_seen: Instant::now(),
            sockets: 0,
        });
        Ok(key)
    }

    /// Releases control held with `key`.
    pub fn release(&self, key: Option<&str>) -> Result<(), ApiError> {
        let mut h = self.holder.lock().unwrap_or_else(|p| p.into_inner());
        match (h.as_ref(), key) {
            (Some(current), Some(k)) if current.key == k => {
                *h = None;
                Ok(())
            }
            (None, _) => Err(ApiError::conflict("nobody holds control")),
            _ => Err(ApiError::conflict("that key does not hold control")),
        }
    }

    /// Checks that `key` holds control (and renews its lease).
    pub fn check(&self, key: Option<&str>) -> Result<(), ApiError> {
        let mut h = self.holder.lock().unwrap_or_else(|p| p.into_inner());
        match (h.as_mut(), key) {
            (Some(current), Some(k)) if current.key == k && !current.lapsed() => {
                current.last_seen = Instant::now();
                Ok(())
            }
            (Some(current), _) if !current.lapsed() => Err(ApiError::conflict(format!(
                "control is held by {:?}: a viewer cannot act on the rig",
                current.name
            ))),
            _ => Err(ApiError::conflict(
                "take control first (POST /api/control) and send its key as X-Zfocus-Control",
            )),
        }
    }

    /// Who holds control, if anyone.
    pub fn holder(&self) -> Option<String> {
        let h = self.holder.lock().unwrap_or_else(|p| p.into_inner());
        h.as_ref().filter(|c| !c.lapsed()).map(|c| c.name.clone())
    }

    /// A WebSocket opened with `key`: while it is open, control does not lapse; when the
    /// last one closes, control is released ([`Control::socket_closed`]).
    pub fn socket_opened(&self, key: &str) -> bool {
        let mut h = self.holder.lock().unwrap_or_else(|p| p.into_inner());
        match h.as_mut() {
            Some(c) if c.key == key => {
                c.sockets += 1;
                true
            }
            _ => false,
        }
    }

    /// The WebSocket opened with `key` closed.
    pub fn socket_closed(&self, key: &str) {
        let mut h = self.holder.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(c) = h.as_mut() {
            if c.key == key {
                c.sockets = c.sockets.saturating_sub(1);
                if c.sockets == 0 {
                    *h = None;
                }
            }
        }
    }
}

impl Holder {
    fn lapsed(&self) -> bool {
        self.sockets == 0 && self.last_seen.elapsed() > CONTROL_LEASE
    }
}

/// A key nobody can guess: 128 bits from the operating system's random source.
fn new_key() -> String {
    let mut bytes = [0u8; 16];
    if getrandom::fill(&mut bytes).is_err() {
        // No OS randomness (not seen on Linux): the std hasher's random seeds and the time.
        use std::hash::{BuildHasher, Hasher};
        for (i, chunk) in bytes.chunks_mut(8).enumerate() {
            let mut h = std::collections::hash_map::RandomState::new().build_hasher();
            h.write_usize(i);
            h.write_u128(
                std::time::SystemTime::now()
                    .duration_since(std::time::UNIX_EPOCH)
                    .map_or(0, |d| d.as_nanos()),
            );
            chunk.copy_from_slice(&h.finish().to_le_bytes());
        }
    }
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// A request for the frame loop: one at a time, between frames.
#[derive(Debug, Clone, PartialEq)]
pub enum Job {
    /// The rig's status and the lock's.
    Status,
    /// The rig's description.
    Info,
    /// Move an axis to a position, or by a step, um.
    Move {
        /// The axis.
        axis: zfocus_protocol::Axis,
        /// Where to, um.
        to_um: Option<f64>,
        /// Or by how much, um.
        by_um: Option<f64>,
    },
    /// Stop every axis and release the lock.
    Stop,
    /// Engage the lock on a target defocus, or release it.
    Lock {
        /// Engage (true) or release.
        on: bool,
        /// The target defocus, um.
        target_um: f64,
    },
    /// One autofocus run of a strategy, by its command-line name.
    Autofocus {
        /// The strategy.
        strategy: crate::autofocus::Strategy,
    },
    /// Calibrate a new depth model by a sweep of the piezo about where it is (the object
    /// must be in focus there), and use it.
    Calibrate {
        /// The sweep's half range, um.
        half_range_um: f64,
        /// Its step, um.
        step_um: f64,
    },
    /// Write the depth model in use to a new file.
    SaveModel {
        /// Where (must not exist).
        path: std::path::PathBuf,
    },
    /// Use the depth model in a file.
    LoadModel {
        /// The file.
        path: std::path::PathBuf,
    },
    /// The depth model's calibration curve: its training depths and focus measures.
    Curve,
    /// Bring the pipette's tip into focus with the manipulator (the pipette servo), from
    /// where it is; each field overrides the service's option of that name.
    Servo {
        /// The lowest position the tip may be sent to, um.
        floor_um: Option<f64>,
        /// The tip region's focus offset, um.
        roi_offset_um: Option<f64>,
        /// Stop below this classifier confidence.
        min_confidence: Option<f64>,
    },
}

impl Job {
    /// The request's name in messages.
    pub fn name(&self) -> &'static str {
        match self {
            Job::Status => "status",
            Job::Info => "info",
            Job::Move { .. } => "move",
            Job::Stop => "stop",
            Job::Lock { .. } => "lock",
            Job::Autofocus { .. } => "autofocus",
            Job::Calibrate { .. } => "calibrate",
            Job::SaveModel { .. } => "model save",
            Job::LoadModel { .. } => "model load",
            Job::Curve => "model curve",
            Job::Servo { .. } => "servo",
        }
    }
}

/// A job's answer: the JSON to send back, or why it failed.
pub type JobResult = Result<serde_json::Value, ApiError>;

/// What the server and the frame loop share.
#[derive(Debug)]
pub struct Shared {
    /// Jobs for the loop, each with the channel its answer goes back on.
    pub jobs: std::sync::mpsc::Sender<(Job, tokio::sync::oneshot::Sender<JobResult>)>,
    /// Every frame's telemetry and every event, as JSON text.
    pub telemetry: tokio::sync::broadcast::Sender<Arc<str>>,
    /// The newest live frame.
    pub live: tokio::sync::watch::Sender<Option<Arc<LiveFrame>>>,
    /// Set by `POST /api/stop`: the running job's next command is refused.
    pub cancel: Arc<AtomicBool>,
    /// Set when the service is ending.
    pub ending: Arc<AtomicBool>,
    /// Who controls the rig.
    pub control: Control,
    /// The rig's description and the service's set-up, for `GET /api/info`.
    pub info: serde_json::Value,
    /// The token every request must carry when bound beyond loopback.
    pub token: Option<String>,
}

impl Shared {
    /// Whether the service is ending.
    pub fn is_ending(&self) -> bool {
        self.ending.load(Ordering::SeqCst)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frames::{Frame, Pixels};

    fn frame(w: u32, h: u32, bits: u8, pixels: Pixels) -> Frame {
        Frame {
            index: 7,
            timestamp_s: 0.0,
            width_px: w,
            height_px: h,
            bit_depth: bits,
            pixels,
            truth: None,
            notes: Vec::new(),
        }
    }

    #[test]
    fn the_live_frame_is_block_averaged_to_the_largest_side_asked_for() {
        // 6 x 4, 8-bit, values = x + 10 y; at most 3 px a side: 2 x 2 blocks.
        let p: Vec<u8> = (0..4)
            .flat_map(|y| (0..6).map(move |x| x + 10 * y))
            .collect();
        let f = LiveFrame::of(&frame(6, 4, 8, Pixels::Gray8(p.clone())), 3);
        assert_eq!((f.width, f.height, f.frame), (3, 2, 7));
        // Block (0,0): 0, 1, 10, 11 -> 5 (integer mean of 22 / 4).
        assert_eq!(f.pixels, vec![5, 7, 9, 25, 27, 29]);
        // Small enough already: the pixels as they are.
        let same = LiveFrame::of(&frame(6, 4, 8, Pixels::Gray8(p.clone())), 256);
        assert_eq!((same.width, same.height), (6, 4));
        assert_eq!(same.pixels, p);
        // 12-bit: scaled to 8 bits.
        let deep = LiveFrame::of(&frame(2, 1, 12, Pixels::Gray16(vec![4095, 16])), 256);
        assert_eq!(deep.pixels, vec![255, 1]);
        let msg = deep.to_message();
        assert_eq!(&msg[..10], &[b'Z', b'F', 2, 0, 1, 0, 7, 0, 0, 0]);
        assert_eq!(&msg[10..], &[255, 1]);
    }

    #[test]
    fn control_is_held_by_one_key_and_released_by_it_or_its_last_socket() {
        let c = Control::default();
        assert!(c.check(None).is_err());
        let key = c.take("script").unwrap();
        assert_eq!(c.holder().as_deref(), Some("script"));
        let refused = c.take("other").unwrap_err();
        assert_eq!(refused.status, 409);
        assert!(refused.error.contains("script"), "{}", refused.error);
        assert!(c.check(Some(&key)).is_ok());
        assert!(c.check(Some("guess")).is_err());
        assert!(c.release(Some("guess")).is_err());
        assert!(c.socket_opened(&key));
        assert!(!c.socket_opened("guess"));
        c.socket_closed(&key);
        assert_eq!(c.holder(), None, "the last socket closed");
        let again = c.take("other").unwrap();
        c.release(Some(&again)).unwrap();
        assert_eq!(c.holder(), None);
    }
}
