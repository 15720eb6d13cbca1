//! The physically based brightfield microscope camera (issue 3, "Optics").
//!
//! Owns everything from a scene's geometry to a camera frame: scalar wave optics for
//! transmitted light through transparent objects (multi-slice angular-spectrum
//! propagation, objective pupil, Köhler illumination by a few incoherent source
//! points), the camera (sampling, vignetting, shot and read noise, bit depth), the
//! scenes of the two seed papers, and z trajectories. It uses only `std`, `rustfft` and
//! `rand`; it does not touch the rig, the plant or the firmware: the caller passes the
//! defocus (see [`defocus_um`]) and pose of each frame.
//!
//! # Public API
//! ```text
//! CameraConfig { width_px, height_px, pixel_um, magnification, na, immersion_index,
//!                medium_index, wavelength_um, condenser_na, source_points,
//!                full_well_e, exposure, read_noise_e, bit_depth: BitDepth, vignetting,
//!                threads }
//! CameraConfig::oil_100x() / air_4x() -> CameraConfig      // paper 1 / paper 2 set-ups
//! CameraConfig::validate(&self) -> Result<(), CameraError>
//! CameraConfig::depth_of_field_um(&self) -> f64
//! BitDepth::{Eight, Twelve, Sixteen}; BitDepth::from_bits(u32) -> Result<BitDepth, CameraError>
//! Microscope::new(CameraConfig) -> Result<Microscope, CameraError>
//! Scene::by_name(&str) -> Result<Scene, CameraError>        // Scene::NAMES
//! Scene::{PlatformA, PlatformB}(PlatformParams), Scene::{RobotA, RobotB}(RobotParams),
//! Scene::Pipette(PipetteParams), Scene::Custom(CustomScene { body: Body, takes_pose })
//! Scene::name(&self) -> &'static str; Scene::camera_config(&self) -> CameraConfig
//! Scene::takes_pose(&self) -> bool; Scene::body(&self, Option<Pose>) -> Result<Body, CameraError>
//! Pose { pitch_deg, roll_deg, yaw_deg }                     // Pose::FLAT
//! SceneRenderer::new(Scene, &Microscope) -> Result<SceneRenderer, CameraError>
//! SceneRenderer::render(&mut self, defocus_um: f64, pose: Option<Pose>, seed: u64)
//!     -> Result<RawImage, CameraError>
//! SceneRenderer::render_into(&mut self, f64, Option<Pose>, u64, &mut RawImage) -> Result<(), CameraError>
//! SceneRenderer::intensity(&mut self, f64, Option<Pose>) -> Result<&[f32], CameraError>
//! SceneRenderer::precompute_time(&self) -> Duration
//! RawImage { width: u32, height: u32, bit_depth: u8, pixels: Vec<u16> }
//! Trajectory::{Static, Sine, Triangle, RandomWalk(RandomWalk)}; Trajectory::z_um(&self, t_s) -> f64
//! RandomWalk::new(start_um, rms_step_um, dt_s, (min_um, max_um), duration_s, seed)
//! defocus_um(object_z_um, stage_z_um, focal_plane_z_um) -> f64
//! frame_seed(seed, frame_index) -> u64
//! ```
//!
//! # Conventions
//! Lengths in micrometres at the sample, z away from the objective, and
//! `defocus = z_object - z_focal_plane` (DESIGN.md): positive means the object is
//! beyond the focal plane, i.e. the light leaving it travels `defocus` before reaching
//! the focal plane. A scene's defocus is that of its reference plane (see [`Scene`]);
//! a feature at height `h` above it is in focus at defocus `-h`. The light (from the
//! condenser) travels towards `-z`.
//!
//! # Example
//! ```no_run
//! use zfocus_hil_sim::camera::{Microscope, Scene, SceneRenderer};
//! let scene = Scene::by_name("platform-a")?;
//! let camera = Microscope::new(scene.camera_config())?;
//! let mut renderer = SceneRenderer::new(scene, &camera)?;
//! let frame = renderer.render(0.5, None, 1)?;
//! assert_eq!(frame.pixels.len(), 256 * 256);
//! # Ok::<(), zfocus_hil_sim::camera::CameraError>(())
//! ```

mod config;
mod error;
mod fft2;
mod geometry;
mod illumination;
mod microscope;
mod propagation;
mod render;
mod scene;
mod sensor;
mod slicing;
mod trajectory;

pub use config::{BitDepth, CameraConfig};
pub use error::CameraError;
pub use geometry::{
    mul, rot_x, rot_y, rot_z, Body, Material, Part, Rotation, Shape, Slicing, IDENTITY,
};
pub use microscope::Microscope;
pub use render::{SceneRenderer, MAX_DEFOCUS_UM};
pub use scene::{CustomScene, PipetteParams, PlatformParams, Pose, RobotParams, Scene};
pub use sensor::RawImage;
pub use trajectory::{defocus_um, RandomWalk, Trajectory};

/// A per-frame noise seed from a run's seed and the frame's index (SplitMix64 finaliser
/// over both), so consecutive frames get unrelated noise.
pub fn frame_seed(seed: u64, frame_index: u64) -> u64 {
    let mut z = seed ^ frame_index.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}
