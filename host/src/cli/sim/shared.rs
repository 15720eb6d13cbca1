//! What the `zfocus sim` subcommands share: the report of what a command wrote, the
//! renderer of a camera set-up, progress bars and CSV cells.

use std::io::IsTerminal as _;
use std::path::{Path, PathBuf};

use anyhow::Context as _;
use indicatif::{ProgressBar, ProgressStyle};
use zfocus::frames::Pose;
use zfocus::sim::{Microscope, Scene, SceneRenderer};

use super::config::CameraSetup;

/// What a command wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct SimReport {
    /// The subcommand, e.g. "stack".
    pub command: &'static str,
    /// The scene(s).
    pub scenes: Vec<&'static str>,
    /// Frames (images) rendered.
    pub frames: usize,
    /// Frame size, px.
    pub width_px: u32,
    /// Frame size, px.
    pub height_px: u32,
    /// Camera bits.
    pub bit_depth: u8,
    /// Sample-plane pixel size, um (of the first scene).
    pub pixel_um: f64,
    /// Files written, the main one first.
    pub files: Vec<PathBuf>,
    /// Smallest and largest defocus rendered, um.
    pub defocus_range_um: (f64, f64),
    /// Wall time, seconds.
    pub elapsed_s: f64,
}

/// The scene's renderer with its own camera preset at `bit_depth`.
pub fn renderer(setup: &CameraSetup) -> anyhow::Result<SceneRenderer> {
    renderer_for_scene(Scene::by_name(setup.scene)?, setup)
}

/// [`renderer`] for a scene with its own parameters.
pub fn renderer_for_scene(scene: Scene, setup: &CameraSetup) -> anyhow::Result<SceneRenderer> {
    let mut camera = scene.camera_config();
    camera.bit_depth = setup.bit_depth;
    let camera = Microscope::new(camera)
        .with_context(|| format!("cannot set up the camera for scene {}", setup.scene))?;
    SceneRenderer::new(scene, &camera)
        .with_context(|| format!("cannot prepare scene {}", setup.scene))
}

/// A progress bar on stderr when it is a terminal, else one that draws nothing.
pub fn progress(len: usize, what: &str) -> ProgressBar {
    if !std::io::stderr().is_terminal() {
        return ProgressBar::hidden();
    }
    let bar = ProgressBar::new(len as u64);
    let style = ProgressStyle::with_template(
        "{msg:>10} [{bar:40}] {pos}/{len} frames, {per_sec}, {eta} left",
    )
    .map(|s| s.progress_chars("=> "))
    .unwrap_or_else(|_| ProgressStyle::default_bar());
    bar.set_style(style);
    bar.set_message(what.to_owned());
    bar
}

/// Creates the folder that will hold `path`, if it has one.
pub fn create_parent(path: &Path) -> anyhow::Result<()> {
    match path.parent().filter(|p| !p.as_os_str().is_empty()) {
        Some(dir) => std::fs::create_dir_all(dir)
            .with_context(|| format!("cannot create the folder {}", dir.display())),
        None => Ok(()),
    }
}

/// The pose columns of a CSV (none without a pose).
pub fn pose_header(pose: bool) -> &'static [&'static str] {
    if pose {
        &["pitch_deg", "roll_deg", "yaw_deg"]
    } else {
        &[]
    }
}

/// A pose's CSV cells.
pub fn pose_fields(p: Option<Pose>) -> Vec<String> {
    p.map(|p| vec![num(p.pitch_deg), num(p.roll_deg), num(p.yaw_deg)])
        .unwrap_or_default()
}

/// A number as a CSV cell.
pub fn num(x: f64) -> String {
    zfocus::frames::write::csv_number(x)
}

/// The smallest and largest of the values added.
pub struct Range(pub f64, pub f64);

impl Range {
    /// Nothing added yet.
    pub fn new() -> Range {
        Range(f64::INFINITY, f64::NEG_INFINITY)
    }
    /// Adds `x`.
    pub fn add(&mut self, x: f64) {
        self.0 = self.0.min(x);
        self.1 = self.1.max(x);
    }
}
