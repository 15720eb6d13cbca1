//! The `--estimator gpr|cnn|hybrid` options that `track` and `analyze` share (paper 1,
//! Fig. 5; [`zfocus::hybrid`]), their validation, and the robots' pose-keyed GPR set on
//! the simulated rig (few-shot calibration sweeps, one per pose, on first use).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context as _};
use clap::{Args, ValueEnum};

use zfocus::cnn::{BackendChoice, Classifier, ModelSource};
use zfocus::depth::{DepthModel, ModelSet};
use zfocus::hybrid::{CnnDepth, Estimator, EstimatorFigures};

/// `--estimator`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum EstimatorArg {
    /// A fixed pose's GPR from the focus measures: absolute depth (Table 2's GPR-based model).
    Gpr,
    /// The CNN's depth level: absolute depth, variance spread^2 + width^2/12 (Table 2's ResNet).
    Cnn,
    /// Both (paper 1, Fig. 5): the CNN's depth level (absolute) and the increment of the GPR
    /// the CNN's pose selects, fused by the controller's Kalman filter (eq. 11).
    Hybrid,
}

impl From<EstimatorArg> for Estimator {
    fn from(e: EstimatorArg) -> Estimator {
        match e {
            EstimatorArg::Gpr => Estimator::Gpr,
            EstimatorArg::Cnn => Estimator::Cnn,
            EstimatorArg::Hybrid => Estimator::Hybrid,
        }
    }
}

/// `--cnn-depth`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum CnnDepthArg {
    /// The most probable depth level's centre (paper 1's z_d).
    Level,
    /// The probability-weighted mean of the level centres.
    Mean,
}

impl From<CnnDepthArg> for CnnDepth {
    fn from(c: CnnDepthArg) -> CnnDepth {
        match c {
            CnnDepthArg::Level => CnnDepth::Level,
            CnnDepthArg::Mean => CnnDepth::Mean,
        }
    }
}

/// The CNN side of `--estimator`.
#[derive(Debug, Clone, Args)]
pub struct CnnArgs {
    /// The CNN (ONNX, its .json card beside it) for --estimator cnn|hybrid and --compare
    /// (default: the shipped models/SCENE.onnx, e.g. models/robot-a.onnx, built in).
    #[arg(long, value_name = "ONNX")]
    pub cnn_model: Option<PathBuf>,
    /// Inference engine of the CNN.
    #[arg(long, value_enum, default_value = "auto")]
    pub backend: BackendChoice,
    /// Which CNN depth is measured: the probability-weighted mean of the level centres (a
    /// continuous estimate, finer than the levels), or the most probable level's centre
    /// (paper 1's z_d, quantised to the 1 um levels).
    #[arg(long, value_enum, default_value = "mean")]
    pub cnn_depth: CnnDepthArg,
    /// Hybrid: a factor on the GPR increments' sigma. Their joint-posterior sigma knows
    /// nothing of the mismatch between the robot's pose and the calibrated one; 2 was chosen
    /// with --increment-gate on tuning runs of their own (`scripts/bench-hybrid.sh --tune`).
    #[arg(long, default_value_t = 2.0, value_name = "X", value_parser = parse_scale)]
    pub increment_sigma_scale: f64,
    /// Hybrid: drop an increment when its pose model's absolute depth (this frame's or the
    /// previous one's) is more than K standard deviations from the CNN's depth: near focus,
    /// a model calibrated a few degrees from the robot's pose can fold. `none`: keep every
    /// increment. The default was chosen with the scale above, on the same tuning runs.
    #[arg(long, value_name = "K|none", default_value = GATE_DEFAULT, value_parser = parse_gate)]
    pub increment_gate: Gate,
    /// Also replay all three estimators (gpr, cnn, hybrid) through the controller's filter on
    /// the same frames, and print their RMSEs side by side (needs the truth).
    #[arg(long)]
    pub compare: bool,
}

/// `--increment-gate`'s default (`scripts/bench-hybrid.sh --tune`).
const GATE_DEFAULT: &str = "1.5";

/// `--increment-gate`: a number of standard deviations, or no gate (`None`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Gate(pub Option<f64>);

/// `--increment-gate K|none`: a positive number of standard deviations, or no gate.
fn parse_gate(s: &str) -> Result<Gate, String> {
    if s == "none" {
        return Ok(Gate(None));
    }
    match s.parse::<f64>() {
        Ok(k) if k.is_finite() && k > 0.0 => Ok(Gate(Some(k))),
        _ => Err(format!(
            "`{s}`: give a positive number of standard deviations, or `none`"
        )),
    }
}

/// `--increment-sigma-scale X`: a positive, finite factor.
fn parse_scale(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(x) if x.is_finite() && x > 0.0 => Ok(x),
        _ => Err(format!(
            "`{s}`: give a positive factor on the increments' sigma"
        )),
    }
}

/// The CNN: `--cnn-model`, or the shipped `models/<scene>.onnx` (compiled into the
/// binary) when `scene` is given and has one.
pub fn cnn_path(a: &CnnArgs, scene: Option<&str>) -> anyhow::Result<ModelSource> {
    if let Some(p) = &a.cnn_model {
        if !p.is_file() {
            bail!(
                "--cnn-model {}: no such file (the robots' CNNs are models/robot-a.onnx and models/robot-b.onnx, built in: leave --cnn-model out to use them)",
                p.display()
            );
        }
        return Ok(ModelSource::File(p.clone()));
    }
    let Some(scene) = scene else {
        bail!("no --cnn-model given: pass the CNN, e.g. --cnn-model models/robot-a.onnx");
    };
    match zfocus::cnn::shipped::by_name(scene) {
        Some(m) => Ok(ModelSource::Shipped(m)),
        None => bail!("no --cnn-model given and zfocus ships no CNN for {scene}: pass --cnn-model"),
    }
}

/// Loads the CNN `source` names (its heads are checked by `HybridEstimator::new`).
pub fn load_cnn(source: &ModelSource, backend: BackendChoice) -> anyhow::Result<Classifier> {
    Classifier::load_from(source, backend).with_context(|| format!("cannot load the CNN {source}"))
}

/// Reads a GPR file that is either a model set or a single model (a set of one, filed
/// under its pose or `fallback_label`).
pub fn read_gpr_set(path: &Path, fallback_label: &str) -> anyhow::Result<ModelSet> {
    let text = zfocus::infile::read_text(path)
        .with_context(|| format!("cannot read the GPR models {}", path.display()))?;
    if let Ok(set) = ModelSet::from_json(&text) {
        return Ok(set);
    }
    let model = DepthModel::from_json(&text).with_context(|| {
        format!(
            "{} is neither a zfocus model set nor a depth model",
            path.display()
        )
    })?;
    let mut set = ModelSet::new();
    let label = model.pose().unwrap_or(fallback_label).to_owned();
    set.insert(label, model)?;
    Ok(set)
}

/// Prints the three estimators' figures side by side.
pub fn print_compare(figs: &[EstimatorFigures]) {
    println!("  estimator   raw RMSE (um)   fused RMSE (um)   accepted  outliers  invalid");
    for f in figs {
        let o = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.4}"));
        println!(
            "  {:<10}  {:>13}   {:>15}   {:>8}  {:>8}  {:>7}",
            f.estimator.name(),
            o(f.raw_rmse_um),
            o(f.fused_rmse_um),
            f.accepted,
            f.outliers,
            f.invalid
        );
    }
}

/// Few-shot calibration of a robot's GPR at one pose on the simulated rig (paper 1: "for a
/// microrobot with a specific pose, a series of images with various depth levels"): a
/// piezo sweep over +-[`ROBOT_SWEEP_UM`] in [`ROBOT_STEP_UM`] steps,
/// all nine focus measures, 5-fold cross-validation (for `--sigma-scale auto`).
#[cfg(feature = "sim")]
pub fn calibrate_robot_pose(
    scene: &str,
    pose: zfocus::hybrid::PoseKey,
    seed: u64,
) -> anyhow::Result<DepthModel> {
    let n = (2.0 * ROBOT_SWEEP_UM / ROBOT_STEP_UM).round() as usize;
    let positions: Vec<f64> = (0..=n)
        .map(|i| -ROBOT_SWEEP_UM + ROBOT_STEP_UM * i as f64)
        .collect();
    let swept = zfocus::sim::calibration_sweep(
        scene,
        &positions,
        seed,
        (f64::from(pose.pitch_deg), f64::from(pose.roll_deg)),
        |_| (),
    )?;
    // All nine measures, spectral included: paper 1 takes more measures for accuracy, and
    // the increments need a GPR whose frame-to-frame noise is small (4 measures: CV RMSE
    // about 0.1 um on robot-a, all nine: about 0.01 um).
    fit(
        &swept,
        zfocus::depth::FeatureChoice::All,
        true,
        scene,
        Some(pose.label()),
    )
}

/// A sweep's GPR: the nine focus measures of each frame (the spectral one when
/// `spectral`), `features` of them fitted, 5-fold cross-validation (for
/// `--sigma-scale auto`), labelled with `scene` and `pose`.
#[cfg(feature = "sim")]
pub fn fit(
    swept: &zfocus::calibrate::Swept,
    features: zfocus::depth::FeatureChoice,
    spectral: bool,
    scene: &str,
    pose: Option<String>,
) -> anyhow::Result<DepthModel> {
    let opts = zfocus::calibrate::CalibrateOptions {
        features,
        folds: 5,
        fit: zfocus::depth::FitOptions::default(),
        scene: Some(scene.to_owned()),
        pose,
        ..zfocus::calibrate::CalibrateOptions::default()
    };
    Ok(zfocus::calibrate::fit_swept(
        swept,
        zfocus::calibrate::Region::Whole,
        spectral,
        &opts,
        |_| (),
    )?
    .model)
}

/// The focus measures of track's built-in calibrations.
pub use zfocus::calibrate::TRACK_FEATURES;

/// Half range of a robot pose's calibration sweep, um (the CNN's depth levels span +-5).
pub const ROBOT_SWEEP_UM: f64 = 5.0;

/// Step of a robot pose's calibration sweep, um.
pub const ROBOT_STEP_UM: f64 = 0.05;

/// The platforms' GPR: the model in `file`, or the calibration sweep `track` and `serve`
/// do without one (the rig's piezo over +-3 um in 0.01 um steps, noise seed `seed + 1000`,
/// the four [`TRACK_FEATURES`], 5-fold cross-validation); `on_step` is told each step.
#[cfg(feature = "sim")]
pub fn platform_model(
    file: Option<&Path>,
    scene: &str,
    seed: u64,
    on_step: impl FnMut(usize),
) -> anyhow::Result<DepthModel> {
    if let Some(p) = file {
        let text = zfocus::infile::read_text(p)
            .with_context(|| format!("cannot read the model {}", p.display()))?;
        return DepthModel::from_json(&text)
            .with_context(|| format!("{} is not a zfocus depth model", p.display()));
    }
    let positions: Vec<f64> = (0..=600).map(|i| -3.0 + 0.01 * f64::from(i)).collect();
    let swept =
        zfocus::sim::calibration_sweep(scene, &positions, seed + 1000, (0.0, 0.0), on_step)?;
    fit(
        &swept,
        zfocus::depth::FeatureChoice::Named(TRACK_FEATURES.map(String::from).to_vec()),
        false,
        scene,
        None,
    )
}
