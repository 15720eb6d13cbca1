//! The camera seam: what the closed loops (autofocus, the focus lock, the pipette servo,
//! calibration sweeps, tracking) need of a camera they trigger, and how it fails. The
//! simulated cameras implement it (`sim::rig::RigCamera`, `sim::camera::SimCamera`, with
//! the `sim` feature); recorded data
//! stays behind [`crate::frames::FrameSource`]. Live GenICam cameras (GigE Vision, USB3
//! Vision) implement it in [`genicam`] (the `genicam` feature), with their pixel formats
//! in [`pixels`] and their clocks put on the controller's in [`timebase`].

#[cfg(feature = "genicam")]
pub mod genicam;
pub mod pixels;
pub mod timebase;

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
    /// A live camera's stream stalled: no frame within the expected time.
    #[error("camera {camera}: no frame within {waited_s:.2} s (the stream stalled: is the camera still acquiring, the cable in, the trigger arriving?)")]
    Stalled {
        /// The camera's id.
        camera: String,
        /// How long the capture waited, s.
        waited_s: f64,
    },
    /// A live camera delivered only incomplete frames (packets lost on the way).
    #[error("camera {camera}: {frames} incomplete frames in a row ({status}); packets are being lost: raise the socket buffer (run as root, or net.core.rmem_max), lower the frame rate or the region, or use jumbo frames")]
    Incomplete {
        /// The camera's id.
        camera: String,
        /// Incomplete frames in a row.
        frames: u32,
        /// The last one's status, as aravis names it.
        status: String,
    },
    /// A live camera went away (unplugged, powered off, its control channel lost).
    #[error("camera {camera}: the camera went away (its control channel was lost: unplugged, powered off, or taken by another program)")]
    Lost {
        /// The camera's id.
        camera: String,
    },
    /// A software-triggered live camera refused the trigger.
    #[error("camera {camera}: the software trigger was refused: {detail}")]
    Trigger {
        /// The camera's id.
        camera: String,
        /// What the camera said.
        detail: String,
    },
    /// A live camera delivered a frame the host cannot read.
    #[error("camera {camera}: {detail}")]
    Format {
        /// The camera's id.
        camera: String,
        /// What was wrong.
        detail: String,
    },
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

    /// For a camera on the controller's clock by measurement (a live camera after
    /// `sync_controller`): renews that measurement when it is due, with a few status
    /// exchanges through `stage`, so that a long run follows the clocks' drift. Returns
    /// the exchanges made (0: not due, or a camera that needs none).
    fn keep_in_sync(&mut self, _stage: &mut dyn crate::Stage) -> Result<usize, crate::StageError> {
        Ok(0)
    }

    /// How long ago `frame` was exposed, on the host's clock, for a live camera that
    /// knows (the loop's latency); `None` if not.
    fn since_exposure(&self, _frame: &Frame) -> Option<std::time::Duration> {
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
