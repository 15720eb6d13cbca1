//! `zfocus calibrate`: a GPR depth model from a z-stack (paper 1's calibration
//! sweep), from a recorded stack or by sweeping the simulated rig's piezo.
//!
//! `zfocus analyze`: such a model applied to the frames of a stack or video.
//!
//! Parse (clap), validate (before anything is opened), run, print (a table, or
//! one JSON object with `--json`). Exit codes like the rest of the CLI.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{bail, Context as _};
use clap::Args;
use serde_json::json;

use zfocus::calibrate::{
    accuracy, analyze_frames, calibrate, measure_names, sweep, Accuracy, CalibrateOptions,
    Calibration, DepthRow, FeatureExtractor, Label, Region, SweepPlan, ZTable,
};
use zfocus::depth::{DepthModel, FeatureChoice, FitOptions, ModelSet};
use zfocus::frames::Frame;
use zfocus::report::{normalise, Band, Chart, Mark, Series};
use zfocus::vision::{Roi, TrackerConfig};

use crate::cli::common::{
    json_path, note_non_utf8, print_error, progress, report_files, write_file,
};
use zfocus::outfile::Outputs;

/// `long_about` of `zfocus calibrate`.
pub const CALIBRATE_ABOUT: &str = "\
Calibrate a depth-from-focus model (paper 1): focus measures of every frame of a
z-stack, a Gaussian process regression (constant x RBF with one length scale per
feature + white noise) from those measures to the depth, its hyperparameters by
maximising the log marginal likelihood from several starts, and a k-fold
cross-validated RMSE. The model file (JSON) holds everything needed to predict and
to audit: features, scaling, hyperparameters, training set, CV figures, scene.

Where the stack comes from:
  --stack stack.tif [--z stack.csv]   a recorded multi-page TIFF (or a folder of
        images) and its depths: a CSV with a header, one row per frame (a `frame`
        column orders them), depth column defocus_um, stage_z_um or z_um (or
        --z-column NAME). Without --z, the CSV beside the stack (stack.csv).
  --sim --scene platform-a --z-from-um -3 --z-to-um 3 --step-um 0.01
        sweeps the simulated rig's piezo over that defocus range (through the real
        controller over its pseudo-terminal) and renders a frame at each step.

Features: --features auto (paper 1's rule: the two measures with the highest
variance after min-max scaling), all, or a list: entropy,tenengrad,... (the keys
of `zfocus measure`).

Where in each frame: the whole frame (default), --roi x,y,w,h, or --track
(--crop 256x256): a crop that follows the object's intensity-weighted centroid.

Examples:
  zfocus sim stack --scene platform-a --z-from-um -3 --z-to-um 3 --step-um 0.01 --out stack.tif
  zfocus calibrate --stack stack.tif --features all --out model.json --report report/
  zfocus calibrate --sim --scene platform-a --z-from-um -3 --z-to-um 3 --step-um 0.006 --out model.json --json";

/// `long_about` of `zfocus analyze`.
pub const ANALYZE_ABOUT: &str = "\
Estimate the depth of the object in every frame of a stack or video with a model
from `zfocus calibrate`: the same focus measures on the same region, then the GPR's
predictive mean and standard deviation. Writes --out CSV with the columns
frame,time_s,depth_um,sigma_um[,truth_um].

With --truth CSV (a depth column as for calibrate, one row per frame) it prints the
RMSE, the MAE and the fraction of frames whose truth lies within 2 sigma. Frames of
another size than the model was calibrated on, or a model whose features are not
focus measures, are refused. A model-set file (models keyed by pose) needs --pose.

With --estimator gpr|cnn|hybrid (paper 1, Fig. 5; see `zfocus track --help`) each frame
becomes the controller's measurements as in `track`, and the controller's Kalman filter
(the firmware's code) runs over them, the stage taken as still: --model is then a model
or a pose-keyed set (the hybrid needs the set: the CNN's pose picks the model, labels
pitchP_rollR), --pose the gpr estimator's pose, --cnn-model the CNN. It writes
frame,time_s,raw_um,fused_um,fused_sigma_um,cnn_pose,truth_um; --compare runs all three
estimators on the frames and prints their RMSEs side by side (with --truth).

Example:
  zfocus sim video --scene platform-a --trajectory sine --amplitude-um 2 --period-s 5 --fps 50 --duration-s 20 --out video.tif
  zfocus analyze --model model.json video.tif --truth video.csv --out depth.csv --report report/
  zfocus analyze --estimator hybrid --compare --model set.json --pose pitch0_roll0 --cnn-model models/robot-a.onnx robot.tif --truth robot.csv --z-column defocus_um --out depth.csv";

/// Where calibration frames come from and where they are measured.
#[derive(Debug, Clone, Args)]
pub struct RegionArgs {
    /// Measure only this rectangle of every frame: x,y,width,height in pixels.
    #[arg(long, value_name = "x,y,w,h", conflicts_with = "track")]
    pub roi: Option<String>,
    /// Follow the object: measure a crop centred on its intensity-weighted centroid.
    #[arg(long)]
    pub track: bool,
    /// Size of the tracking crop, WxH pixels.
    #[arg(
        long,
        value_name = "WxH",
        default_value = "256x256",
        requires = "track"
    )]
    pub crop: String,
}

/// `zfocus calibrate`: the command line.
#[derive(Debug, Clone, Args)]
pub struct CalibrateArgs {
    /// A recorded z-stack: a multi-page TIFF or a folder of images.
    #[arg(long, value_name = "FILE", conflicts_with_all = ["sim", "port"])]
    pub stack: Option<PathBuf>,
    /// The stack's depths (CSV); default: the CSV beside the stack.
    #[arg(long, value_name = "CSV", requires = "stack")]
    pub z: Option<PathBuf>,
    /// The depth column of the CSV (default: defocus_um, stage_z_um or z_um).
    #[arg(long, value_name = "NAME")]
    pub z_column: Option<String>,
    /// Sweep the simulated rig's piezo and render the frames.
    #[arg(long, conflicts_with = "port")]
    pub sim: bool,
    /// A controller's serial port: sweep its piezo through the Stage trait.
    #[arg(long, value_name = "PATH")]
    pub port: Option<String>,
    /// The camera of a --port sweep: sim:SCENE (the simulated camera, rendering at the
    /// position the controller reports); there is no hardware camera driver yet.
    #[arg(long, value_name = "CAMERA", requires = "port")]
    pub camera: Option<String>,
    /// Scene of the simulated sweep (platform-a, platform-b, robot-a, robot-b, pipette).
    #[arg(long, default_value = "platform-a")]
    pub scene: String,
    /// Start of the sweep, defocus um.
    #[arg(long, default_value_t = -3.0, allow_negative_numbers = true)]
    pub z_from_um: f64,
    /// End of the sweep, defocus um.
    #[arg(long, default_value_t = 3.0, allow_negative_numbers = true)]
    pub z_to_um: f64,
    /// Step of the sweep, um.
    #[arg(long, default_value_t = 0.01)]
    pub step_um: f64,
    /// Seed of the simulated camera's noise.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Out-of-plane pitch of a simulated robot during the sweep, degrees.
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    pub pitch_deg: f64,
    /// Out-of-plane roll of a simulated robot during the sweep, degrees.
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    pub roll_deg: f64,
    /// The pose this model is for (a label, e.g. pitch10_roll0), recorded in the model.
    #[arg(long, value_name = "LABEL")]
    pub pose: Option<String>,
    /// Also file the model under --pose in this model set (created if missing).
    #[arg(long, value_name = "SET", requires = "pose")]
    pub add_to: Option<PathBuf>,
    /// Features: auto, all, or a comma-separated list of measures.
    #[arg(long, default_value = "auto")]
    pub features: String,
    /// Folds of the cross-validation (0: none).
    #[arg(long, default_value_t = 5)]
    pub folds: usize,
    /// Optimiser starts of the fit.
    #[arg(long, default_value_t = 5)]
    pub starts: usize,
    /// Where in each frame.
    #[command(flatten)]
    pub region: RegionArgs,
    /// The model file to write (JSON); refused if it exists, unless --force.
    #[arg(long, value_name = "FILE")]
    pub out: PathBuf,
    /// Also write plots (PNG and SVG) into this folder.
    #[arg(long, value_name = "DIR")]
    pub report: Option<PathBuf>,
    /// Replace outputs that exist (--out, the plots of --report). An input is never
    /// replaced, with or without --force.
    #[arg(long)]
    pub force: bool,
    /// Print one JSON object.
    #[arg(long)]
    pub json: bool,
}

/// `zfocus analyze`: the command line.
#[derive(Debug, Clone, Args)]
pub struct AnalyzeArgs {
    /// The model file from `zfocus calibrate` (with --estimator: a model or a pose-keyed
    /// model set; not needed for --estimator cnn).
    #[arg(long, value_name = "FILE")]
    pub model: Option<PathBuf>,
    /// For a model-set file: the pose whose model to use (the gpr estimator's pose).
    #[arg(long)]
    pub pose: Option<String>,
    /// Estimate as `track --estimator` does (paper 1, Fig. 5) and run the controller's filter
    /// over the measurements: gpr, cnn (needs --cnn-model) or hybrid (--cnn-model, and a
    /// pose-keyed set as --model). Without it: the GPR's per-frame depth, as before.
    #[arg(long, value_enum)]
    pub estimator: Option<crate::cli::common::estimator::EstimatorArg>,
    /// The CNN and the comparison (with --estimator).
    #[command(flatten)]
    pub cnn: crate::cli::common::estimator::CnnArgs,
    /// With --estimator: process noise of the filter, nm^2/s^3 (default: the controller's).
    #[arg(long, value_name = "Q")]
    pub process_noise: Option<f32>,
    /// With --estimator: the frame rate, when the frames carry no times (a folder of images).
    #[arg(long)]
    pub fps: Option<f64>,
    /// The stack or video (multi-page TIFF, or a folder of images).
    #[arg(value_name = "FILE")]
    pub input: PathBuf,
    /// True depths, one row per frame (CSV, as for calibrate --z).
    #[arg(long, value_name = "CSV")]
    pub truth: Option<PathBuf>,
    /// The depth column of the truth CSV.
    #[arg(long, value_name = "NAME")]
    pub z_column: Option<String>,
    /// Where in each frame (must match the calibration).
    #[command(flatten)]
    pub region: RegionArgs,
    /// Worker threads (default: all cores; a tracked region uses one).
    #[arg(long)]
    pub threads: Option<usize>,
    /// The per-frame CSV to write; refused if it exists, unless --force.
    #[arg(long, value_name = "FILE")]
    pub out: PathBuf,
    /// Also write plots (PNG and SVG) into this folder.
    #[arg(long, value_name = "DIR")]
    pub report: Option<PathBuf>,
    /// Replace outputs that exist (--out, the plots of --report). An input is never
    /// replaced, with or without --force.
    #[arg(long)]
    pub force: bool,
    /// Print one JSON object.
    #[arg(long)]
    pub json: bool,
}

fn region(args: &RegionArgs) -> anyhow::Result<Region> {
    if let Some(s) = &args.roi {
        let roi: Roi = s.parse().map_err(|e| anyhow::anyhow!("--roi: {e}"))?;
        if roi.width < 3 || roi.height < 3 {
            bail!("--roi {roi} is smaller than the 3x3 px the focus measures need");
        }
        return Ok(Region::Fixed(roi));
    }
    if args.track {
        let (w, h) = args
            .crop
            .split_once('x')
            .and_then(|(w, h)| Some((w.trim().parse().ok()?, h.trim().parse().ok()?)))
            .filter(|&(w, h): &(usize, usize)| w >= 3 && h >= 3)
            .ok_or_else(|| {
                anyhow::anyhow!(
                    "--crop {:?}: expected WxH in pixels, at least 3x3, e.g. 256x256",
                    args.crop
                )
            })?;
        return Ok(Region::Track(TrackerConfig {
            crop_width: w,
            crop_height: h,
            ..TrackerConfig::default()
        }));
    }
    Ok(Region::Whole)
}

/// Validated `zfocus calibrate`.
struct CalibrateConfig {
    source: Source,
    z_column: Option<String>,
    region: Region,
    options: CalibrateOptions,
    out: PathBuf,
    add_to: Option<PathBuf>,
    report: Option<PathBuf>,
    json: bool,
}

enum Source {
    Stack {
        path: PathBuf,
        z: PathBuf,
    },
    Sim {
        scene: String,
        positions: Vec<f64>,
        seed: u64,
        pitch_deg: f64,
        roll_deg: f64,
    },
    Port {
        port: String,
        scene: String,
        positions: Vec<f64>,
        seed: u64,
    },
}

/// The plots `calibrate --report` writes.
const CALIBRATE_REPORT: &[&str] = &["focus_measures", "gpr_fit", "residuals"];
/// The plots `analyze --report` writes.
const ANALYZE_REPORT: &[&str] = &["depth_vs_time", "residual_vs_time"];

/// Most frames a calibration takes (the fit is O(n^3)).
const MAX_FRAMES: usize = zfocus::depth::gp::MAX_TRAINING_SAMPLES;

fn validate_calibrate(a: CalibrateArgs) -> anyhow::Result<CalibrateConfig> {
    let features: FeatureChoice = a
        .features
        .parse()
        .map_err(|e| anyhow::anyhow!("--features: {e}"))?;
    if let FeatureChoice::Named(names) = &features {
        let known = measure_names();
        if let Some(n) = names.iter().find(|n| !known.contains(n)) {
            bail!(
                "--features: unknown measure {n:?}; the measures are {}",
                known.join(", ")
            );
        }
    }
    if a.folds == 1 {
        bail!("--folds 1: cross-validation needs at least 2 folds (0 turns it off)");
    }
    if a.starts == 0 {
        bail!("--starts must be at least 1");
    }
    let source = if let Some(path) = a.stack {
        let z = match a.z {
            Some(z) => z,
            None => zfocus::frames::Sidecar::beside(&path).ok_or_else(|| {
                anyhow::anyhow!(
                    "no --z given and no CSV beside {} (expected {}); give the depths with --z FILE",
                    path.display(),
                    path.with_extension("csv").display()
                )
            })?,
        };
        Source::Stack { path, z }
    } else if let Some(port) = &a.port {
        let scene = match a.camera.as_deref() {
            Some(c) if c.starts_with("sim:") => c["sim:".len()..].to_string(),
            Some(c) => bail!(
                "--camera {c:?}: the only camera so far is sim:SCENE (the simulated camera, \
                 rendering at the position the controller reports); zfocus has no driver for \
                 a hardware camera yet: record the stack with your acquisition software and \
                 run `zfocus calibrate --stack stack.tif --z z.csv`"
            ),
            None => bail!(
                "calibrate --port needs --camera: zfocus has no driver for a hardware camera \
                 yet, so use --camera sim:SCENE (the simulated camera on this stage), or \
                 record the stack with your acquisition software and run \
                 `zfocus calibrate --stack stack.tif --z z.csv`"
            ),
        };
        #[cfg(feature = "sim")]
        zfocus::sim::Scene::by_name(&scene)
            .map_err(|e| anyhow::anyhow!("--camera sim:{scene}: {e}"))?;
        Source::Port {
            port: port.clone(),
            scene,
            positions: sweep_positions(a.z_from_um, a.z_to_um, a.step_um)?,
            seed: a.seed,
        }
    } else if a.sim {
        #[cfg(feature = "sim")]
        zfocus::sim::Scene::by_name(&a.scene).map_err(|e| anyhow::anyhow!("--scene: {e}"))?;
        let positions = sweep_positions(a.z_from_um, a.z_to_um, a.step_um)?;
        for (flag, v) in [("--pitch-deg", a.pitch_deg), ("--roll-deg", a.roll_deg)] {
            if !v.is_finite() || v.abs() > 90.0 {
                bail!("{flag} {v}: expected an angle within +-90 degrees");
            }
        }
        Source::Sim {
            scene: a.scene,
            positions,
            seed: a.seed,
            pitch_deg: a.pitch_deg,
            roll_deg: a.roll_deg,
        }
    } else {
        bail!("nothing to calibrate on: give --stack FILE (a recorded z-stack) or --sim (sweep the simulated rig)");
    };
    {
        let mut outputs = Outputs::new(a.force);
        if let Source::Stack { path, z } = &source {
            outputs = outputs.input(path).input(z);
        }
        outputs.check_file(&a.out)?;
        if let Some(set) = &a.add_to {
            // Read and written back whole: it may exist, but it is not the model or an input.
            outputs.claim(set)?;
            if let Source::Stack { path, z } = &source {
                let mut set_check = Outputs::new(true).input(path).input(z);
                set_check.check_file(set)?;
            }
        }
        if let Some(dir) = &a.report {
            outputs.check_files_in(
                dir,
                report_files(CALIBRATE_REPORT).iter().map(String::as_str),
            )?;
        }
    }
    let scene = match &source {
        Source::Sim { scene, .. } => Some(scene.clone()),
        Source::Port { scene, .. } => Some(scene.clone()),
        Source::Stack { .. } => None,
    };
    Ok(CalibrateConfig {
        source,
        z_column: a.z_column,
        region: region(&a.region)?,
        options: CalibrateOptions {
            features,
            folds: a.folds,
            fit: FitOptions {
                starts: a.starts,
                ..FitOptions::default()
            },
            scene,
            pose: a.pose,
            ..CalibrateOptions::default()
        },
        out: a.out,
        add_to: a.add_to,
        report: a.report,
        json: a.json,
    })
}

/// The defocus positions of a sweep from `from` to `to` (inclusive) in steps of `step`, um.
fn sweep_positions(from: f64, to: f64, step: f64) -> anyhow::Result<Vec<f64>> {
    if !(from.is_finite() && to.is_finite()) || from >= to {
        bail!("--z-from-um {from} must be below --z-to-um {to}");
    }
    if !(step.is_finite() && step > 0.0) {
        bail!("--step-um {step} must be a positive number");
    }
    if from.abs().max(to.abs()) > 40.0 {
        bail!(
            "--z-from-um/--z-to-um reach {} um from focus; the piezo sweep is centred at 50 um \
             of its 0..100 um travel, so stay within +-40 um",
            from.abs().max(to.abs())
        );
    }
    let n = ((to - from) / step + 1e-9).floor() as usize + 1;
    if n > MAX_FRAMES {
        bail!(
            "the sweep has {n} frames; at most {MAX_FRAMES} can be fitted: use a larger --step-um"
        );
    }
    Ok((0..n).map(|i| from + i as f64 * step).collect())
}

/// Runs `zfocus calibrate`; returns the exit code.
pub fn main_calibrate(args: CalibrateArgs, usage: u8) -> ExitCode {
    let json = args.json;
    let config = match validate_calibrate(args) {
        Ok(c) => c,
        Err(e) => {
            print_error(&format!("{e:#}"), json);
            return ExitCode::from(usage);
        }
    };
    match run_calibrate(&config) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            print_error(&format!("{e:#}"), json);
            ExitCode::FAILURE
        }
    }
}

/// A sweep's depths and description, after its frames were measured.
struct SweepFigures {
    z_um: Vec<f64>,
    what: String,
}

/// Frames and their depths.
pub(super) struct Sweep {
    pub(super) frames: Vec<Frame>,
    pub(super) z_um: Vec<f64>,
    what: String,
}

fn load_stack(path: &Path, z: &Path, column: Option<&str>) -> anyhow::Result<Sweep> {
    let table = ZTable::read(z, column)?;
    let mut source = zfocus::frames::open(path)?;
    let frames = source.read_all()?;
    if frames.len() != table.z_um.len() {
        return Err(zfocus::calibrate::CalibrateError::ZCount {
            path: z.to_owned(),
            z: table.z_um.len(),
            frames: frames.len(),
        }
        .into());
    }
    if frames.len() > MAX_FRAMES {
        bail!(
            "{} has {} frames; at most {MAX_FRAMES} can be fitted",
            path.display(),
            frames.len()
        );
    }
    Ok(Sweep {
        frames,
        z_um: table.z_um,
        what: format!(
            "{} ({} column {})",
            path.display(),
            z.display(),
            table.column
        ),
    })
}

/// Sweeps the simulated rig's piezo (the manipulator for the pipette) over `positions`
/// (defocus, um): [`zfocus::sim::calibration_sweep`], with a progress bar.
#[cfg(feature = "sim")]
fn sim_sweep(
    scene: &str,
    positions: &[f64],
    seed: u64,
    pose_deg: (f64, f64),
) -> anyhow::Result<Sweep> {
    let bar = progress(positions.len(), "sweep");
    let swept = zfocus::sim::calibration_sweep(scene, positions, seed, pose_deg, |_| bar.inc(1))?;
    bar.finish_and_clear();
    Ok(Sweep {
        frames: swept.frames,
        z_um: swept.z_um,
        what: format!("simulated sweep of {scene}, {} frames", positions.len()),
    })
}

/// Sweeps the piezo of the controller on `port` through the [`zfocus::Stage`] trait
/// (the library's sweep, each frame labelled where the controller's sensor says the
/// piezo is), with the simulated camera rendering each frame there (the object in focus
/// at the sweep's centre, 50 um).
#[cfg(feature = "sim")]
fn port_sweep(port: &str, scene: &str, positions: &[f64], seed: u64) -> anyhow::Result<Sweep> {
    use std::cell::RefCell;
    use std::rc::Rc;
    use zfocus::sim::camera::{
        renderer_for, Mount, SimCamera, SimCameraConfig, StageSample, StageTruth, StageTruthError,
    };
    use zfocus::sim::{Scene, Trajectory};
    use zfocus::{Axis, AxisSelect, SerialStage, Stage, StageInfo, StageStatus};

    /// The one stage, shared by the sweep (which moves it) and the camera (which renders
    /// where the controller reports the axes).
    #[derive(Clone)]
    struct Shared(Rc<RefCell<SerialStage>>);
    impl StageTruth for Shared {
        fn sample(&mut self, t_s: f64) -> Result<StageSample, StageTruthError> {
            let s = self.0.borrow_mut().status()?;
            let at = |axis| s.axis(axis).map_or(f64::NAN, |a| a.position_um);
            Ok(StageSample {
                t_s,
                piezo_um: at(Axis::Piezo),
                manipulator_um: at(Axis::Manipulator),
            })
        }
    }
    impl Stage for Shared {
        fn info(&mut self) -> Result<StageInfo, zfocus::StageError> {
            self.0.borrow_mut().info()
        }
        fn status(&mut self) -> Result<StageStatus, zfocus::StageError> {
            self.0.borrow_mut().status()
        }
        fn move_to(&mut self, axis: Axis, um: f64) -> Result<(), zfocus::StageError> {
            self.0.borrow_mut().move_to(axis, um)
        }
        fn move_by(&mut self, axis: Axis, um: f64) -> Result<(), zfocus::StageError> {
            self.0.borrow_mut().move_by(axis, um)
        }
        fn set_speed(&mut self, axis: Axis, v: f64) -> Result<(), zfocus::StageError> {
            self.0.borrow_mut().set_speed(axis, v)
        }
        fn stop(&mut self, axes: AxisSelect) -> Result<(), zfocus::StageError> {
            self.0.borrow_mut().stop(axes)
        }
        fn home(&mut self, axis: Axis) -> Result<(), zfocus::StageError> {
            self.0.borrow_mut().home(axis)
        }
        fn clear_faults(&mut self) -> Result<(), zfocus::StageError> {
            self.0.borrow_mut().clear_faults()
        }
        fn wait_settled(
            &mut self,
            axes: AxisSelect,
            timeout_s: f64,
        ) -> Result<StageStatus, zfocus::StageError> {
            self.0.borrow_mut().wait_settled(axes, timeout_s)
        }
    }

    let scene_v = Scene::by_name(scene)?;
    if Mount::for_scene(&scene_v) != Mount::Piezo {
        bail!(
            "--camera sim:{scene}: a --port sweep moves the piezo; {scene} rides the manipulator"
        );
    }
    let renderer = renderer_for(scene_v).context("cannot set up the simulated camera")?;
    let stage = Shared(Rc::new(RefCell::new(
        SerialStage::open(port).with_context(|| format!("cannot open {port}"))?,
    )));
    let centre_um = 50.0;
    let mut camera = SimCamera::new(
        renderer,
        stage.clone(),
        SimCameraConfig {
            object: Trajectory::Static { z_um: 0.0 },
            focal_plane_z_um: centre_um,
            mount: Mount::Piezo,
            pose: None,
            fps: 1000.0,
            frames: None,
            seed,
        },
    );
    let plan = SweepPlan {
        axis: Axis::Piezo,
        centre_um,
        offsets_um: positions.to_vec(),
        settle_timeout_s: 30.0,
        label: Label::Truth,
        return_to_centre: false,
    };
    // Ctrl-C, SIGTERM or a failed step stop the piezo this sweep moved (common::stopping).
    let _critical = zfocus::interrupt::Critical::enter();
    let bar = progress(positions.len(), "sweep");
    let swept =
        sweep(&mut stage.clone(), &mut camera, &plan, |_| bar.inc(1)).map_err(anyhow::Error::from);
    bar.finish_and_clear();
    let swept = crate::cli::common::stopping(&mut stage.0.borrow_mut(), swept)?;
    Ok(Sweep {
        frames: swept.frames,
        z_um: swept.z_um,
        what: format!(
            "piezo sweep of the controller on {port} with the simulated {scene} camera, {} frames",
            positions.len()
        ),
    })
}

#[cfg(not(feature = "sim"))]
fn port_sweep(_: &str, _: &str, _: &[f64], _: u64) -> anyhow::Result<Sweep> {
    bail!("this zfocus was built without the simulated camera (feature `sim`)")
}

#[cfg(not(feature = "sim"))]
fn sim_sweep(_: &str, _: &[f64], _: u64, _: (f64, f64)) -> anyhow::Result<Sweep> {
    bail!("this zfocus was built without the simulated rig (feature `sim`)")
}

fn run_calibrate(c: &CalibrateConfig) -> anyhow::Result<()> {
    let sweep = match &c.source {
        Source::Stack { path, z } => load_stack(path, z, c.z_column.as_deref())?,
        Source::Sim {
            scene,
            positions,
            seed,
            pitch_deg,
            roll_deg,
        } => sim_sweep(scene, positions, *seed, (*pitch_deg, *roll_deg))?,
        Source::Port {
            port,
            scene,
            positions,
            seed,
        } => port_sweep(port, scene, positions, *seed)?,
    };
    let first = sweep.frames.first().context("the stack has no frames")?;
    let mut ex = FeatureExtractor::new(c.region, true);
    let size = ex.measured_size(first.width_px, first.height_px);
    let bar = progress(sweep.frames.len(), "measure");
    let mut rows = Vec::with_capacity(sweep.frames.len());
    for f in &sweep.frames {
        rows.push(ex.measure(f)?.values);
        bar.inc(1);
    }
    bar.finish_and_clear();
    // Only the measures are fitted: the frames' memory goes back before the fit's.
    let Sweep { frames, z_um, what } = sweep;
    drop(frames);
    let sweep = SweepFigures { z_um, what };
    let names = measure_names();
    let cal = calibrate(&names, &rows, &sweep.z_um, size, &c.options)
        .with_context(|| format!("calibrating on {}", sweep.what))?;
    write_model(&c.out, &cal.model)?;
    let mut written = vec![c.out.display().to_string()];
    if let (Some(set_path), Some(pose)) = (&c.add_to, &c.options.pose) {
        add_to_set(set_path, pose, &cal.model)?;
        written.push(set_path.display().to_string());
    }
    if let Some(dir) = &c.report {
        for p in calibration_plots(dir, &names, &rows, &sweep.z_um, &cal)? {
            written.push(p.display().to_string());
        }
    }
    let s = cal.summary();
    if c.json {
        let mut v = json!({ "source": sweep.what, "model": json_path(&c.out), "fit": s, "written": written });
        note_non_utf8(&mut v, &[&c.out]);
        println!("{v}");
    } else {
        println!("calibrated on {}", sweep.what);
        if let Some(p) = &c.options.pose {
            println!("  pose              {p}");
        }
        println!("  features          {}", s.features.join(", "));
        println!("  constant          {:.6}", s.constant);
        let ls: Vec<String> = s.length_scales.iter().map(|l| format!("{l:.4}")).collect();
        println!("  length scales     {}", ls.join(", "));
        println!("  noise level       {:.3e}", s.noise_level);
        println!("  log marginal lik. {:.3}", s.log_marginal_likelihood);
        match (s.cv_rmse_um, s.cv_mae_um, s.cv_within_2_sigma) {
            (Some(r), Some(m), Some(w)) => println!(
                "  {}-fold CV         RMSE {r:.4} um, MAE {m:.4} um, {:.1} % within 2 sigma, \
                 residual/sigma {:.2}",
                s.folds,
                w * 100.0,
                s.cv_residual_over_sigma.unwrap_or(f64::NAN)
            ),
            _ => println!("  cross-validation  off (--folds 0)"),
        }
        println!(
            "  fit time          {:.3} s (CV {:.3} s)",
            s.fit_time_s, s.cv_time_s
        );
        for w in &written {
            println!("wrote {w}");
        }
    }
    Ok(())
}

/// Files `model` under `pose` in the model set at `path` (a new set if there is no
/// file), replacing an earlier model for that pose.
fn add_to_set(path: &Path, pose: &str, model: &DepthModel) -> anyhow::Result<()> {
    let mut set = if path.exists() {
        let text = zfocus::infile::read_text(path)
            .with_context(|| format!("cannot read the model set {}", path.display()))?;
        ModelSet::from_json(&text)
            .with_context(|| format!("{} is not a zfocus model set", path.display()))?
    } else {
        ModelSet::new()
    };
    set.insert(pose, model.clone())?;
    write_file(path, &set.to_json()?)
        .with_context(|| format!("cannot write the model set {}", path.display()))
}

fn write_model(path: &Path, model: &DepthModel) -> anyhow::Result<()> {
    write_file(path, &model.to_json()?)
}

fn calibration_plots(
    dir: &Path,
    names: &[String],
    rows: &[[f64; 9]],
    z: &[f64],
    cal: &Calibration,
) -> anyhow::Result<Vec<PathBuf>> {
    let mut order: Vec<usize> = (0..z.len()).collect();
    order.sort_by(|&a, &b| z[a].total_cmp(&z[b]));
    let mut out = Vec::new();
    let series = names
        .iter()
        .enumerate()
        .map(|(j, n)| {
            let col: Vec<f64> = order.iter().map(|&i| rows[i][j]).collect();
            let norm = normalise(&col);
            Series {
                name: n.clone(),
                points: order.iter().zip(norm).map(|(&i, v)| (z[i], v)).collect(),
                mark: Mark::Line,
            }
        })
        .collect();
    out.extend(
        Chart {
            title: "Focus measures against depth (min-max normalised)".into(),
            x_label: "defocus z (um)".into(),
            y_label: "normalised measure".into(),
            series,
            band: None,
        }
        .write(dir, "focus_measures")?,
    );
    if let Some(cv) = &cal.cv {
        let held: Vec<_> = order.iter().map(|&i| (z[i], cv.held_out[i])).collect();
        out.extend(
            Chart {
                title: format!(
                    "GPR, {}-fold held-out estimates (RMSE {:.3} um)",
                    cv.folds, cv.rmse
                ),
                x_label: "true z (um)".into(),
                y_label: "estimated z (um)".into(),
                series: vec![
                    Series::dots("estimate", held.iter().map(|(t, p)| (*t, p.mean)).collect()),
                    Series::line("truth", held.iter().map(|(t, _)| (*t, *t)).collect()),
                ],
                band: Some(Band {
                    name: "+-2 sigma".into(),
                    points: held
                        .iter()
                        .map(|(t, p)| (*t, p.mean - 2.0 * p.sigma, p.mean + 2.0 * p.sigma))
                        .collect(),
                }),
            }
            .write(dir, "gpr_fit")?,
        );
        out.extend(
            Chart {
                title: "Held-out residuals against depth".into(),
                x_label: "true z (um)".into(),
                y_label: "estimate - truth (um)".into(),
                series: vec![Series::dots(
                    "residual",
                    held.iter().map(|(t, p)| (*t, p.mean - t)).collect(),
                )],
                band: Some(Band {
                    name: "+-2 sigma".into(),
                    points: held
                        .iter()
                        .map(|(t, p)| (*t, -2.0 * p.sigma, 2.0 * p.sigma))
                        .collect(),
                }),
            }
            .write(dir, "residuals")?,
        );
    }
    Ok(out)
}

/// Runs `zfocus analyze`; returns the exit code.
pub fn main_analyze(args: AnalyzeArgs, usage: u8) -> ExitCode {
    let json = args.json;
    let reg = match region(&args.region) {
        Ok(r) => r,
        Err(e) => {
            print_error(&format!("{e:#}"), json);
            return ExitCode::from(usage);
        }
    };
    if args.threads == Some(0) {
        print_error("--threads must be at least 1", json);
        return ExitCode::from(usage);
    }
    if let Err(e) = validate_analyze_estimator(&args) {
        print_error(&format!("{e:#}"), json);
        return ExitCode::from(usage);
    }
    if let Err(e) = check_analyze_outputs(&args) {
        print_error(&format!("{e:#}"), json);
        return ExitCode::from(usage);
    }
    match run_analyze(&args, reg) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            print_error(&format!("{e:#}"), json);
            ExitCode::FAILURE
        }
    }
}

/// `analyze`'s outputs against its inputs (the frames, the sidecar beside them, the
/// models, the truth), before anything is read.
fn check_analyze_outputs(a: &AnalyzeArgs) -> anyhow::Result<()> {
    let mut outputs = Outputs::new(a.force).input(&a.input);
    if let Some(s) = zfocus::frames::Sidecar::beside(&a.input) {
        outputs = outputs.input(&s);
    }
    let others = [
        a.model.as_deref(),
        a.truth.as_deref(),
        a.cnn.cnn_model.as_deref(),
    ];
    outputs = outputs.inputs(others.into_iter().flatten());
    outputs.check_file(&a.out)?;
    if let Some(dir) = &a.report {
        outputs.check_files_in(dir, report_files(ANALYZE_REPORT).iter().map(String::as_str))?;
    }
    Ok(())
}

fn load_model(path: &Path, pose: Option<&str>) -> anyhow::Result<DepthModel> {
    let bytes = zfocus::infile::read_bounded(path)
        .with_context(|| format!("cannot read the model {}", path.display()))?;
    let text = String::from_utf8(bytes).map_err(|_| {
        anyhow::anyhow!(
            "{} is not a zfocus depth model (not a JSON text file)",
            path.display()
        )
    })?;
    match pose {
        None => DepthModel::from_json(&text).with_context(|| {
            format!(
                "{} is not a zfocus depth model (a model set needs --pose)",
                path.display()
            )
        }),
        Some(p) => {
            let set = ModelSet::from_json(&text)
                .with_context(|| format!("{} is not a zfocus model set", path.display()))?;
            Ok(set.get(p)?.clone())
        }
    }
}

/// From this many frames on, `analyze` prepares the model's fast variances first (one
/// eigendecomposition, about 0.3 s at 1000 training frames, saves about 0.15 ms a frame).
const FAST_VARIANCE_FRAMES: usize = 1000;

fn run_analyze(a: &AnalyzeArgs, reg: Region) -> anyhow::Result<()> {
    if a.estimator.is_some() || a.cnn.compare {
        return run_analyze_estimator(a, reg);
    }
    let path = a.model.as_ref().context(
        "--model is needed: a GPR model from `zfocus calibrate` (or use --estimator cnn --cnn-model ONNX)",
    )?;
    let mut model = load_model(path, a.pose.as_deref())?;
    let t0 = Instant::now();
    let mut source = zfocus::frames::open(&a.input)?;
    let frames = source.read_all()?;
    let read_s = t0.elapsed().as_secs_f64();
    if frames.is_empty() {
        bail!("{} has no frames", a.input.display());
    }
    let truth = read_truth(a.truth.as_deref(), a.z_column.as_deref(), frames.len())?;
    let threads = a
        .threads
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    let t_prep = Instant::now();
    if frames.len() >= FAST_VARIANCE_FRAMES {
        model.prepare_fast_variance()?;
    }
    let prepare_s = t_prep.elapsed().as_secs_f64();
    let t1 = Instant::now();
    let rows = analyze_frames(&model, &frames, reg, truth.as_deref(), threads)
        .with_context(|| format!("analysing {}", a.input.display()))?;
    let analyse_s = t1.elapsed().as_secs_f64();
    write_depth_csv(&a.out, &rows)?;
    let acc = accuracy(&rows);
    let mut written = vec![a.out.display().to_string()];
    if let Some(dir) = &a.report {
        for p in analysis_plots(dir, &rows, acc.as_ref())? {
            written.push(p.display().to_string());
        }
    }
    let n = rows.len();
    let fps = n as f64 / analyse_s.max(1e-9);
    if a.json {
        let mut v = json!({
            "input": json_path(&a.input), "model": json_path(path), "frames": n,
            "read_s": read_s, "prepare_s": prepare_s, "analyse_s": analyse_s,
            "frames_per_s": fps,
            "accuracy": acc, "written": written,
        });
        note_non_utf8(&mut v, &[&a.input, path, &a.out]);
        println!("{v}");
    } else {
        println!(
            "analysed {n} frames of {} with {}",
            a.input.display(),
            path.display()
        );
        println!(
            "  read {read_s:.3} s, prepare {prepare_s:.3} s; measure + predict {analyse_s:.3} s ({fps:.0} frames/s)"
        );
        if let Some(acc) = acc {
            print_accuracy(&acc);
        }
        for w in &written {
            println!("wrote {w}");
        }
    }
    Ok(())
}

/// `--truth`: the true z of each frame (column `z_column`, default as `ZTable` reads it),
/// which must have one row per frame.
fn read_truth(
    path: Option<&Path>,
    z_column: Option<&str>,
    frames: usize,
) -> anyhow::Result<Option<Vec<f64>>> {
    let Some(p) = path else {
        return Ok(None);
    };
    let t = ZTable::read(p, z_column)?;
    if t.z_um.len() != frames {
        return Err(zfocus::calibrate::CalibrateError::ZCount {
            path: p.to_path_buf(),
            z: t.z_um.len(),
            frames,
        }
        .into());
    }
    Ok(Some(t.z_um))
}

fn print_accuracy(a: &Accuracy) {
    println!(
        "  against truth     RMSE {:.4} um, MAE {:.4} um, {:.1} % within 2 sigma ({} frames)",
        a.rmse_um,
        a.mae_um,
        a.within_2_sigma * 100.0,
        a.frames
    );
}

fn write_depth_csv(path: &Path, rows: &[DepthRow]) -> anyhow::Result<()> {
    use std::fmt::Write as _;
    let truth = rows.iter().any(|r| r.truth_um.is_some());
    let mut s = String::from(if truth {
        "frame,time_s,depth_um,sigma_um,truth_um\n"
    } else {
        "frame,time_s,depth_um,sigma_um\n"
    });
    for r in rows {
        let _ = write!(s, "{},{},{},{}", r.index, r.time_s, r.depth_um, r.sigma_um);
        if truth {
            match r.truth_um {
                Some(t) => {
                    let _ = write!(s, ",{t}");
                }
                None => s.push(','),
            }
        }
        s.push('\n');
    }
    write_file(path, &s)
}

fn analysis_plots(
    dir: &Path,
    rows: &[DepthRow],
    acc: Option<&Accuracy>,
) -> anyhow::Result<Vec<PathBuf>> {
    let mut series = vec![Series::line(
        "estimate",
        rows.iter().map(|r| (r.time_s, r.depth_um)).collect(),
    )];
    if acc.is_some() {
        series.push(Series {
            name: "truth".into(),
            points: rows
                .iter()
                .filter_map(|r| Some((r.time_s, r.truth_um?)))
                .collect(),
            mark: Mark::Line,
        });
    }
    let title = match acc {
        Some(a) => format!("Depth against time (RMSE {:.3} um)", a.rmse_um),
        None => "Depth against time".into(),
    };
    let mut out = Chart {
        title,
        x_label: "time (s)".into(),
        y_label: "defocus (um)".into(),
        series,
        band: Some(Band {
            name: "+-2 sigma".into(),
            points: rows
                .iter()
                .map(|r| {
                    (
                        r.time_s,
                        r.depth_um - 2.0 * r.sigma_um,
                        r.depth_um + 2.0 * r.sigma_um,
                    )
                })
                .collect(),
        }),
    }
    .write(dir, "depth_vs_time")?;
    if acc.is_some() {
        out.extend(
            Chart {
                title: "Residual against time".into(),
                x_label: "time (s)".into(),
                y_label: "estimate - truth (um)".into(),
                series: vec![Series {
                    name: "residual".into(),
                    points: rows
                        .iter()
                        .filter_map(|r| Some((r.time_s, r.depth_um - r.truth_um?)))
                        .collect(),
                    mark: Mark::Dots,
                }],
                band: None,
            }
            .write(dir, "residual_vs_time")?,
        );
    }
    Ok(out)
}

/// The `--estimator` flags of `analyze`, checked before anything is read.
fn validate_analyze_estimator(a: &AnalyzeArgs) -> anyhow::Result<()> {
    use zfocus::hybrid::Estimator;
    let Some(kind) = a.estimator.map(Estimator::from) else {
        if a.cnn.compare {
            bail!("--compare needs --estimator (gpr, cnn or hybrid)");
        }
        for (flag, set) in [
            ("--cnn-model", a.cnn.cnn_model.is_some()),
            ("--process-noise", a.process_noise.is_some()),
            ("--fps", a.fps.is_some()),
        ] {
            if set {
                bail!("{flag} goes with --estimator gpr|cnn|hybrid");
            }
        }
        return Ok(());
    };
    let needs_cnn = kind.needs_cnn() || a.cnn.compare;
    if needs_cnn && a.cnn.cnn_model.is_none() {
        bail!(
            "--estimator {kind}{} needs the CNN: --cnn-model models/robot-a.onnx (or robot-b)",
            if a.cnn.compare { " --compare" } else { "" }
        );
    }
    if (kind != Estimator::Cnn || a.cnn.compare) && a.model.is_none() {
        bail!("--estimator {kind}{} needs the GPR: --model FILE (a pose-keyed set from `zfocus calibrate --pose pitchP_rollR --add-to SET` for the hybrid)", if a.cnn.compare { " --compare" } else { "" });
    }
    if let Some(f) = a.fps {
        if !(f.is_finite() && f > 0.0) {
            bail!("--fps {f} must be a positive number");
        }
    }
    if let Some(q) = a.process_noise {
        if !(q.is_finite() && q > 0.0) {
            bail!("--process-noise {q} must be finite and > 0");
        }
    }
    Ok(())
}

/// `analyze --estimator`: each frame through [`zfocus::hybrid::HybridEstimator`], the
/// measurements through the controller's filter (the stage taken as still).
fn run_analyze_estimator(a: &AnalyzeArgs, reg: Region) -> anyhow::Result<()> {
    use crate::cli::common::estimator;
    use zfocus::hybrid::{Estimator, EstimatorConfig, HybridEstimator, RunFrame, SigmaScale};
    let kind = a.estimator.map_or(Estimator::Gpr, Estimator::from);
    let estimators = if a.cnn.compare {
        Estimator::ALL.to_vec()
    } else {
        vec![kind]
    };
    let set = match &a.model {
        Some(p) => estimator::read_gpr_set(p, a.pose.as_deref().unwrap_or("model"))?,
        None => ModelSet::new(),
    };
    let classifier = if estimators.iter().any(|e| e.needs_cnn()) {
        let path = estimator::cnn_path(&a.cnn, None)?;
        let c = estimator::load_cnn(&path, a.cnn.backend)?;
        if !a.json {
            eprintln!("backend: {}", c.backend().describe());
        }
        Some(c)
    } else {
        None
    };
    let mut est = HybridEstimator::new(
        EstimatorConfig {
            estimators: estimators.clone(),
            cnn_depth: a.cnn.cnn_depth.into(),
            sigma_scale: SigmaScale::Auto,
            increment_sigma_scale: a.cnn.increment_sigma_scale,
            increment_gate: a.cnn.increment_gate.0,
            gpr_pose: a.pose.clone(),
            region: reg,
        },
        classifier,
        set,
        None,
    )?;
    let mut source = zfocus::frames::open(&a.input)?;
    let frames = source.read_all()?;
    if frames.is_empty() {
        bail!("{} has no frames", a.input.display());
    }
    // The models against the frames (size; a file says nothing of its scene) before any
    // frame is estimated, with the message the plain GPR path gives.
    est.check_fits(&zfocus::fit::FrameSpec {
        size_px: [frames[0].width_px, frames[0].height_px],
        scene: None,
    })
    .with_context(|| format!("analysing {}", a.input.display()))?;
    let times: Vec<f64> = match a.fps {
        Some(f) => (0..frames.len()).map(|i| i as f64 / f).collect(),
        None => frames.iter().map(|f| f.timestamp_s).collect(),
    };
    // NaN times fail too.
    if let Some(i) = times
        .windows(2)
        .position(|w| w[1].partial_cmp(&w[0]) != Some(std::cmp::Ordering::Greater))
    {
        bail!(
            "{}: frame {} is not later than frame {} ({} s, {} s); the filter needs the frames' times: pass --fps",
            a.input.display(),
            i + 1,
            i,
            times[i + 1],
            times[i]
        );
    }
    let truth = read_truth(a.truth.as_deref(), a.z_column.as_deref(), frames.len())?;
    let mut run = Vec::with_capacity(frames.len());
    for (f, &t) in frames.iter().zip(&times) {
        let e = est
            .estimate(f)
            .with_context(|| format!("frame {} of {}", f.index, a.input.display()))?;
        run.push(RunFrame {
            time_s: t,
            stage_um: 0.0,
            estimate: e,
        });
    }
    let tuning = {
        let mut t = zfocus_firmware::default_filter_tuning();
        if let Some(q) = a.process_noise {
            t.process_noise_nm2_per_s3 = q;
        }
        t
    };
    let fused = zfocus::hybrid::replay(kind, &run, tuning);
    {
        use std::fmt::Write as _;
        let mut s = String::from("frame,time_s,raw_um,fused_um,fused_sigma_um,cnn_pose,truth_um\n");
        let o = |v: Option<f64>| v.map_or_else(String::new, |v| v.to_string());
        for (i, r) in run.iter().enumerate() {
            let _ = writeln!(
                s,
                "{},{},{},{},{},{},{}",
                frames[i].index,
                r.time_s,
                o(r.estimate.raw_um(kind)),
                o(fused.fused_um[i]),
                o(fused.fused_sigma_um[i]),
                r.estimate.cnn.map_or_else(String::new, |c| c.pose.label()),
                o(truth.as_ref().map(|t| t[i]))
            );
        }
        write_file(&a.out, &s)?;
    }
    let figures = truth
        .as_ref()
        .map(|t| zfocus::hybrid::compare(&estimators, &run, t, tuning));
    if a.json {
        let mut v = json!({
                "input": json_path(&a.input), "model": a.model.as_deref().map(json_path), "estimator": kind, "frames": run.len(),
                "accepted": fused.accepted, "outliers": fused.outliers, "invalid": fused.invalid,
                "gpr_pose": est.gpr_pose(), "frames_without_gpr": est.frames_without_gpr(),
                "increments_gated": est.increments_gated(),
                "compare": figures, "written": [a.out.display().to_string()],
        });
        let mut paths = vec![a.input.as_path(), a.out.as_path()];
        paths.extend(a.model.as_deref());
        note_non_utf8(&mut v, &paths);
        println!("{v}");
    } else {
        println!(
            "analysed {} frames of {} with --estimator {kind} ({} accepted, {} outliers, {} invalid)",
            run.len(),
            a.input.display(),
            fused.accepted,
            fused.outliers,
            fused.invalid
        );
        if let Some(f) = &figures {
            println!("  against truth, through the controller's filter:");
            estimator::print_compare(f);
        }
        println!("wrote {}", a.out.display());
    }
    Ok(())
}
