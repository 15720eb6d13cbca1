//! The camera's error type.
//!
//! Every way configuring the simulated microscope, building a scene or rendering a
//! frame can fail, each naming the bad value and what it must be instead. Nothing in
//! this file knows how frames are rendered.

/// Why a camera, scene, trajectory or frame could not be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CameraError {
    /// A numeric parameter is outside the range the model can simulate.
    #[error("{name} = {value} is invalid: it must be {expected}")]
    InvalidParameter {
        /// The parameter, e.g. `camera.na` or `pipette.tilt_deg`.
        name: &'static str,
        /// The value given.
        value: f64,
        /// What it must be instead, e.g. `in (0, 1.515] (the immersion index)`.
        expected: &'static str,
    },
    /// The bit depth is not one the camera supports.
    #[error("camera.bit_depth = {0} is not supported: use 8, 12 or 16")]
    UnsupportedBitDepth(u32),
    /// A scene name that no scene answers to.
    #[error("unknown scene `{name}`: valid scenes are {valid}")]
    UnknownScene {
        /// The name given.
        name: String,
        /// The valid names, comma separated.
        valid: &'static str,
    },
    /// A pose was given for a scene whose object cannot move out of its plane.
    #[error("scene `{scene}` has no pose: pass `None` (only robot-a and robot-b take a pose)")]
    PoseNotSupported {
        /// The scene's name.
        scene: &'static str,
    },
    /// The pupil does not fit the sampling grid: the field would alias.
    #[error(
        "the pupil (NA / wavelength = {pupil_cycles_per_um:.3} cycles/um) does not fit the \
         sampling grid (Nyquist {nyquist_cycles_per_um:.3} cycles/um): use a smaller pixel, \
         a larger magnification or a smaller NA"
    )]
    PupilUndersampled {
        /// Radius of the pupil in spatial frequency.
        pupil_cycles_per_um: f64,
        /// Nyquist frequency of the sample-plane grid.
        nyquist_cycles_per_um: f64,
    },
    /// The object needs more slices than the renderer will allocate.
    #[error(
        "scene `{scene}` spans {depth_um:.1} um in z, which at {slice_um} um per slice needs \
         {slices} slices (at most {max}): use thicker slices"
    )]
    TooManySlices {
        /// The scene's name.
        scene: &'static str,
        /// The z extent of the object inside the field of view.
        depth_um: f64,
        /// The slice thickness.
        slice_um: f64,
        /// Slices needed.
        slices: usize,
        /// The limit.
        max: usize,
    },
}
