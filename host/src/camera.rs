//! The camera seam: what the closed loops (autofocus, the focus lock, the pipette servo,
//! calibration sweeps, tracking) need of a camera they trigger, and how it fails. The
//! simulated cameras implement it (`sim::rig::RigCamera`, `sim::camera::SimCamera`, with
//! the `sim` feature); recorded data
//! stays behind [`crate::frames::FrameSource`]. A hardware camera is one more implementor.

use crate::fit::FrameSpec;
use crate::frames::{Frame, FrameError};

/// Why a camera gave no frame (or no truth).
#[derive(Debug, thiserror::Error)]
pub enum CaptureError {
    /// Reading or rendering the frame failed.
    #[error("camera: {0}")]
    Frame(#[from] FrameError),
    /// The camera delivered no frame.
    #[error("the camera stopped delivering frames")]
    Stopped,
}

/// A camera a loop can trigger: one frame per call, exposed after the call.
pub trait Camera {
    /// Exposes and reads one frame at the stage's present position.
    fn capture(&mut self) -> Result<Frame, CaptureError>;

    /// The exposure time of `frame` on the controller's clock, us, for a camera whose
    /// clock is synchronised with the controller's (the lock needs it); `None` if not.
    fn controller_time_us(&self, _frame: &Frame) -> Option<u64> {
        None
    }

    /// The true defocus now, um, for a simulated camera that knows it (a referee for
    /// reports; no strategy reads it). `None` on hardware.
    fn true_defocus_um(&mut self) -> Result<Option<f64>, CaptureError> {
        Ok(None)
    }

    /// The frames it will deliver (size, and scene where known), for checking a model
    /// before anything moves ([`crate::fit`]); `None` if the camera cannot say.
    fn frame_spec(&self) -> Option<FrameSpec<'_>> {
        None
    }
}
