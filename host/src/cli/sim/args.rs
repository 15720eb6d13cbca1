//! `zfocus sim` syntax (clap derive). Parsing only; [`super::config`] decides what
//! the values mean and whether they make sense.

pub use crate::cli::common::TrajectoryArg;
use clap::{Args, Subcommand};
use zfocus::sim::Scene;

pub(crate) const SIM_ABOUT: &str = "\
Render frames with the simulated microscope camera: through-focus stacks, videos of a
moving object, labelled data sets, single frames, and contact sheets.

Scenes (each imaged with the set-up of its paper):
  platform-a, platform-b  static 3D-printed microplatforms (paper 1): 100x / NA 1.3 oil,
                          65 nm per pixel, 256 x 256 px
  robot-a, robot-b        four-arm and two-arm mobile microrobots (paper 1), with a pose
                          (--pitch-deg, --roll-deg, --yaw-deg); same camera
  pipette                 a glass micropipette tilted into the sample (paper 2): 4x /
                          NA 0.13 air, 1.625 um per pixel, 800 x 800 px

Units: lengths in micrometres (um) at the sample, angles in degrees, times in seconds.
Defocus = z_object - z_focal_plane: positive means the object is beyond the focal plane
(farther from the objective). Frames are gray, 8-bit by default (--bit-depth 12 or 16
stores values unscaled in 16-bit files). The same arguments and --seed give
byte-identical files.

Long runs show a progress bar when stderr is a terminal. --json prints exactly one JSON
object on stdout, errors included.";

/// `zfocus sim`: options shared by every subcommand, then the subcommand.
#[derive(Debug, Args)]
pub struct SimArgs {
    /// Print exactly one JSON object on stdout, errors too ({"error": "..."}).
    #[arg(long, global = true)]
    pub json: bool,

    /// Replace outputs that exist: the TIFF and the CSV beside it, the frame, the
    /// sheets; a data-set folder is replaced whole, and only if it holds nothing but
    /// a data set's files (c*.png, labels.csv).
    #[arg(long, global = true)]
    pub force: bool,

    /// The sim subcommand.
    #[command(subcommand)]
    pub action: SimAction,
}

/// `zfocus sim` subcommands.
#[derive(Debug, Subcommand)]
pub enum SimAction {
    /// Through-focus z-stack: sweep the stage from --z-from-um to --z-to-um; writes a TIFF stack and a CSV beside it.
    #[command(long_about = STACK_ABOUT)]
    Stack(StackArgs),
    /// A video of the object moving in z along a trajectory (sine, triangle, random walk); TIFF stack + CSV.
    #[command(long_about = VIDEO_ABOUT)]
    Video(VideoArgs),
    /// A labelled classification data set: PNGs in depth classes + labels.csv (paper 2).
    #[command(long_about = DATASET_ABOUT)]
    Dataset(DatasetArgs),
    /// One frame at a given defocus, as PNG or TIFF.
    #[command(long_about = FRAME_ABOUT)]
    Frame(FrameArgs),
    /// Through-focus contact sheets: one PNG strip per scene, for the README.
    #[command(long_about = SHEET_ABOUT)]
    Sheet(SheetArgs),
}

/// A scene name, checked against the camera's catalogue.
fn scene_parser() -> clap::builder::PossibleValuesParser {
    clap::builder::PossibleValuesParser::new(Scene::NAMES)
}

/// Camera options shared by the rendering commands.
#[derive(Debug, Args)]
pub struct CameraArgs {
    /// The scene (see `zfocus sim --help`).
    #[arg(long, value_parser = scene_parser())]
    pub scene: String,

    /// Seed of the sensor noise (and of random poses); the same seed gives the same bytes.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,

    /// Camera ADC bits: 8, 12 or 16.
    #[arg(long, value_name = "BITS", default_value_t = 8)]
    pub bit_depth: u32,
}

/// The pose of a robot scene.
#[derive(Debug, Args)]
pub struct PoseArgs {
    /// Robot pitch (rotation about x, out of plane), degrees in [-90, 90]; robot scenes only. Default 0.
    #[arg(long, value_name = "DEG", allow_negative_numbers = true)]
    pub pitch_deg: Option<f64>,

    /// Robot roll (rotation about y, out of plane), degrees in [-90, 90]; robot scenes only. Default 0.
    #[arg(long, value_name = "DEG", allow_negative_numbers = true)]
    pub roll_deg: Option<f64>,

    /// Robot yaw (rotation in the image plane), degrees; robot scenes only. Default 0.
    #[arg(long, value_name = "DEG", allow_negative_numbers = true)]
    pub yaw_deg: Option<f64>,
}

const STACK_ABOUT: &str = "\
Through-focus z-stack, the paper's piezo calibration sweep on the simulated rig: the
controller moves the axis carrying the object (the piezo for platforms and robots, the
manipulator for the pipette) from --z-from-um to --z-to-um in --step-um steps, both ends
included, relative to the focal plane, which sits at the middle of the axis's travel
(piezo 50 um, manipulator 12500 um). Frame i is exposed at i / --fps s (the move to it is
commanded after frame i - 1) and rendered at the axis's true position then: stage_z_um is
that position, defocus_um that position minus the focal plane's.

Writes --out (a multi-page TIFF, .tif or .tiff, with ImageJ metadata: opens in ImageJ /
Fiji as a z-stack with the spacing set) and a CSV beside it with the same name and .csv:
frame, time_s, stage_z_um, defocus_um (and pitch_deg, roll_deg, yaw_deg for robots).

Example: zfocus sim stack --scene platform-a --z-from-um -3 --z-to-um 3 --step-um 0.01 \\
             --seed 1 --out stack.tif   (601 frames)";

/// `zfocus sim stack`.
#[derive(Debug, Args)]
pub struct StackArgs {
    #[command(flatten)]
    pub camera: CameraArgs,

    #[command(flatten)]
    pub pose: PoseArgs,

    /// First stage position (defocus), um.
    #[arg(long, value_name = "UM", allow_negative_numbers = true)]
    pub z_from_um: f64,

    /// Last stage position (defocus), um; above --z-from-um.
    #[arg(long, value_name = "UM", allow_negative_numbers = true)]
    pub z_to_um: f64,

    /// Step between frames, um; above 0.
    #[arg(long, value_name = "UM", allow_negative_numbers = true)]
    pub step_um: f64,

    /// Frames per second of the sweep (sets the CSV's time_s).
    #[arg(
        long,
        value_name = "HZ",
        default_value_t = 10.0,
        allow_negative_numbers = true
    )]
    pub fps: f64,

    /// Output TIFF stack (.tif or .tiff); the CSV goes beside it.
    #[arg(long, value_name = "PATH")]
    pub out: std::path::PathBuf,
}

const VIDEO_ABOUT: &str = "\
A video of the object moving along z on a still stage (paper 1's tracking experiments):
the object's z follows --trajectory about --center-um; the simulated rig holds the axis
carrying it at --stage-z-um from the focal plane (the middle of the axis's travel: piezo
50 um, manipulator 12500 um), so defocus = object z + stage offset. stage_z_um in the CSV
is the axis's true position at each exposure. Frame i is exposed at i / --fps s;
--duration-s times --fps frames are written.

Trajectories: static (at --center-um), sine and triangle (--amplitude-um, --period-s),
random-walk (Gaussian steps of --rms-step-um per frame, reflected to stay within
--center-um +- --amplitude-um, fixed by --seed).

Writes --out (multi-page TIFF with ImageJ metadata: a time series with the frame interval
set) and a CSV beside it: frame, time_s, object_z_um, stage_z_um, defocus_um (and the pose
for robots).

Example: zfocus sim video --scene robot-a --trajectory sine --amplitude-um 2 --period-s 5 \\
             --fps 50 --duration-s 20 --out video.tif   (1000 frames)";

/// `zfocus sim video`.
#[derive(Debug, Args)]
pub struct VideoArgs {
    #[command(flatten)]
    pub camera: CameraArgs,

    #[command(flatten)]
    pub pose: PoseArgs,

    /// How the object moves in z.
    #[arg(long, value_enum, default_value_t = TrajectoryArg::Sine)]
    pub trajectory: TrajectoryArg,

    /// Centre of the motion (the object's mean z), um.
    #[arg(
        long,
        value_name = "UM",
        default_value_t = 0.0,
        allow_negative_numbers = true
    )]
    pub center_um: f64,

    /// Peak excursion from the centre, um (bounds of the random walk).
    #[arg(
        long,
        value_name = "UM",
        default_value_t = 2.0,
        allow_negative_numbers = true
    )]
    pub amplitude_um: f64,

    /// Period of sine and triangle, seconds; above 0.
    #[arg(
        long,
        value_name = "S",
        default_value_t = 5.0,
        allow_negative_numbers = true
    )]
    pub period_s: f64,

    /// RMS step of the random walk per frame, um.
    #[arg(
        long,
        value_name = "UM",
        default_value_t = 0.05,
        allow_negative_numbers = true
    )]
    pub rms_step_um: f64,

    /// Where the stage (and so the object's zero) sits relative to the focal plane, um
    /// (the simulated rig's axis is held at its focal plane plus this).
    #[arg(
        long,
        value_name = "UM",
        default_value_t = 0.0,
        allow_negative_numbers = true
    )]
    pub stage_z_um: f64,

    /// Frames per second; above 0.
    #[arg(
        long,
        value_name = "HZ",
        default_value_t = 50.0,
        allow_negative_numbers = true
    )]
    pub fps: f64,

    /// Length of the video, seconds; above 0.
    #[arg(
        long,
        value_name = "S",
        default_value_t = 10.0,
        allow_negative_numbers = true
    )]
    pub duration_s: f64,

    /// Output TIFF stack (.tif or .tiff); the CSV goes beside it.
    #[arg(long, value_name = "PATH")]
    pub out: std::path::PathBuf,
}

const DATASET_ABOUT: &str = "\
A labelled data set for depth classification (paper 2): depth classes are intervals of
width --spacing-um centred on --from-um, --from-um + --spacing-um, ..., --to-um (paper 2:
-120 .. 120 um every 30 um, 9 classes). Each class gets --per-class images whose defocus is
drawn uniformly within its interval [centre - spacing/2, centre + spacing/2), from --seed.
--depth-jitter-um narrows that interval to [centre - J/2, centre + J/2); 0 puts every image
exactly at its class centre, like a stage stepped in discrete levels (paper 1's discrete
data set, paper 2's images every 30 um).
For robot scenes each image also gets a random pose: pitch and roll uniform in
+- --max-tilt-deg, yaw uniform in [0, 360). --pose-step-deg S draws pitch and roll from
the grid -max, -max + S, ..., +max instead (paper 1's pose database, 10-degree steps);
--pose-cycle then walks the grid's pitch-roll cells in turn (image n: cell n mod cells)
rather than drawing them, so that a small data set still covers every cell at every
depth class. --yaw-deg fixes the yaw of every image (paper 1 collects its database at yaw 0 and
generates planar rotations from it). All draws come from --seed.

Writes into the folder --out (created if missing): c<class>_<n>.png (class from 0, two
digits; n from 0, four or more digits) and labels.csv: file, class, class_center_um,
defocus_um (and pitch_deg, roll_deg, yaw_deg for robots).

Example: zfocus sim dataset --scene pipette --from-um -120 --to-um 120 --spacing-um 30 \\
             --per-class 200 --seed 7 --out data/   (1800 images)
         zfocus sim dataset --scene robot-a --from-um -5 --to-um 5 --spacing-um 1 \\
             --depth-jitter-um 0.2 --pose-step-deg 10 --yaw-deg 0 --per-class 100 --out robot/";

/// `zfocus sim dataset`.
#[derive(Debug, Args)]
pub struct DatasetArgs {
    #[command(flatten)]
    pub camera: CameraArgs,

    /// Centre of the first class, um.
    #[arg(long, value_name = "UM", allow_negative_numbers = true)]
    pub from_um: f64,

    /// Centre of the last class, um; above --from-um by a whole number of --spacing-um.
    #[arg(long, value_name = "UM", allow_negative_numbers = true)]
    pub to_um: f64,

    /// Class width and distance between class centres, um; above 0.
    #[arg(long, value_name = "UM", allow_negative_numbers = true)]
    pub spacing_um: f64,

    /// Images per class; at least 1.
    #[arg(long, value_name = "N")]
    pub per_class: usize,

    /// Robot scenes: largest |pitch| and |roll| of the random poses, degrees in [0, 90].
    #[arg(
        long,
        value_name = "DEG",
        default_value_t = 20.0,
        allow_negative_numbers = true
    )]
    pub max_tilt_deg: f64,

    /// Width of the defocus interval drawn around each class centre, um, in [0, --spacing-um]; 0 = at the centre (default: --spacing-um).
    #[arg(long, value_name = "UM", allow_negative_numbers = true)]
    pub depth_jitter_um: Option<f64>,

    /// Robot scenes: draw pitch and roll from the grid -max, -max + S, ..., +max (S > 0 divides --max-tilt-deg) instead of uniformly.
    #[arg(long, value_name = "DEG", allow_negative_numbers = true)]
    pub pose_step_deg: Option<f64>,

    /// With --pose-step-deg: give image n of the data set the grid's pitch-roll cell n mod cells (pitch-major) instead of a random one, so every class covers every cell once --per-class reaches the cell count (a pose database collected cell by cell).
    #[arg(long, requires = "pose_step_deg")]
    pub pose_cycle: bool,

    /// Robot scenes: the yaw of every image, degrees (default: uniform in [0, 360)).
    #[arg(long, value_name = "DEG", allow_negative_numbers = true)]
    pub yaw_deg: Option<f64>,

    /// Output folder (created if missing).
    #[arg(long, value_name = "DIR")]
    pub out: std::path::PathBuf,
}

const FRAME_ABOUT: &str = "\
One camera frame of the scene with its reference plane at --defocus-um (the platforms'
base top, the robots' centre, the pipette's tip opening), written as a gray PNG (.png) or
a single-page TIFF (.tif, .tiff); 8-bit unless --bit-depth says otherwise.

Example: zfocus sim frame --scene pipette --defocus-um 60 --out frame.png";

/// `zfocus sim frame`.
#[derive(Debug, Args)]
pub struct FrameArgs {
    #[command(flatten)]
    pub camera: CameraArgs,

    #[command(flatten)]
    pub pose: PoseArgs,

    /// Defocus of the scene's reference plane, um (object z minus focal-plane z; |d| <= 10000).
    #[arg(long, value_name = "UM", allow_negative_numbers = true)]
    pub defocus_um: f64,

    /// Output image: .png, .tif or .tiff.
    #[arg(long, value_name = "PATH")]
    pub out: std::path::PathBuf,
}

const SHEET_ABOUT: &str = "\
Through-focus contact sheets for the README: for each scene, a strip of frames from below
to above focus, each tile labelled with its defocus, written as
<--out>/through-focus-<scene>.png (8-bit gray PNG). Ranges: platforms and robots
-3 .. +3 um (the 100x depth of field is 0.5 um), the pipette -120 .. +120 um (paper 2's
classes; the 4x depth of field is about 60 um). Tiles keep the camera's brightness.

Example: zfocus sim sheet --out docs/img/";

/// `zfocus sim sheet`.
#[derive(Debug, Args)]
pub struct SheetArgs {
    /// Output folder (created if missing).
    #[arg(long, value_name = "DIR")]
    pub out: std::path::PathBuf,

    /// Scenes to draw, comma separated (default: all five).
    #[arg(long, value_delimiter = ',', value_parser = scene_parser())]
    pub scenes: Vec<String>,

    /// Frames per strip; at least 2.
    #[arg(long, value_name = "N", default_value_t = 9)]
    pub frames: usize,

    /// Width of each tile on the sheet, px (16 .. 1024).
    #[arg(long, value_name = "PX", default_value_t = 200)]
    pub tile_px: u32,

    /// Seed of the sensor noise.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
}
