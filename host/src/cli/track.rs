//! `zfocus fuse`: the controller's Kalman filter over a recorded CSV of
//! per-frame measurements (offline tuning).
//!
//! `zfocus track`: the whole loop on the simulated rig, one frame at a time:
//! camera frame -> focus measures -> GPR depth (or, for the robots, the CNN's
//! depth level and the pose-selected GPR's increment: `--estimator`,
//! [`zfocus::hybrid`]) -> `Measurement`s to the controller, whose filter fuses
//! them; with `--lock` the controller's focus lock drives the piezo to hold the
//! object in focus.

use std::process::ExitCode;

use anyhow::{bail, Context as _};
use serde::Serialize;
use serde_json::json;

use zfocus::report::{Chart, Series};

use crate::cli::common::trace::{
    opt, requested_tuning, trace_plots, FilterModel, TraceRow, TRACE_REPORT,
};
use crate::cli::common::{print_error, report_files, write_file};
use zfocus::outfile::Outputs;

mod args;
mod family;
mod live;

pub use args::{TrackArgs, TRACK_ABOUT};

/// The handovers of a run and the true residual around them (+-1 s).
#[derive(Debug, Clone, Serialize)]
pub struct HandoverFigures {
    /// How many.
    pub count: usize,
    /// The largest RMS residual within 1 s of a handover, um (None without any).
    pub worst_residual_rms_um: Option<f64>,
    /// The largest |residual| within 1 s of a handover, um.
    pub worst_residual_peak_um: Option<f64>,
    /// Each handover: time, RMS and peak residual within 1 s.
    pub each: Vec<HandoverRow>,
}

/// One handover.
#[derive(Debug, Clone, Serialize)]
pub struct HandoverRow {
    /// Exposure time of the first frame after it started, s.
    pub time_s: f64,
    /// RMS true residual within 1 s, um.
    pub residual_rms_um: f64,
    /// Largest |true residual| within 1 s, um.
    pub residual_peak_um: f64,
}

/// Window either side of a handover for its residual, s.
const HANDOVER_WINDOW_S: f64 = 1.0;

/// Figures of a tracking run.
#[derive(Debug, Clone, Serialize)]
pub struct TrackSummary {
    /// Frames.
    pub frames: usize,
    /// RMSE of the raw GPR depth against truth, um.
    pub raw_rmse_um: f64,
    /// RMSE of the controller's fused depth against truth, um.
    pub fused_rmse_um: Option<f64>,
    /// Fused / raw.
    pub fused_over_raw: Option<f64>,
    /// RMSE of the settled estimate against truth, um: the fused one, except that a gate
    /// rejection the next frame's estimate confirmed as motion settles at its measurement
    /// (`zfocus::replay::settle`; a frame late, for the record, not for the controller).
    pub settled_rmse_um: Option<f64>,
    /// Settled / raw.
    pub settled_over_raw: Option<f64>,
    /// Frames settled that way (gate rejections, and out-of-range depths, that the next
    /// estimate confirmed).
    pub reversed: usize,
    /// Measurements fused, outliers, others rejected.
    pub accepted: u32,
    /// Outliers.
    pub outliers: u32,
    /// Other rejections.
    pub invalid: u32,
    /// Times the controller's filter re-acquired after a run of gate rejections.
    pub reacquisitions: u32,
    /// The longest run of consecutive frames whose measurement failed the gate.
    pub longest_rejection_run: usize,
    /// Lock only: RMS true defocus minus target after the lock first engaged, um.
    pub lock_rms_residual_um: Option<f64>,
    /// Lock only: frames until the controller first reported Locked.
    pub frames_to_lock: Option<usize>,
    /// Lock only: times the lock was lost.
    pub lock_losses: Option<usize>,
    /// Lock only: why, one reason per loss (`timeout`, `outliers`, `travel`, ...).
    pub lost_reasons: Vec<&'static str>,
    /// Requests the host had to send again (lost or corrupted frames).
    pub retries: u64,
    /// Lock only: the handovers to the manipulator (offload moves the lock started).
    pub handovers: Option<HandoverFigures>,
    /// Lock only: how far the manipulator travelled, um.
    pub manipulator_travel_um: Option<f64>,
    /// Lock only: time the lock spent Saturated (the object beyond reach), s.
    pub saturated_s: Option<f64>,
    /// Lock only: times the lock entered Saturated.
    pub saturations: Option<usize>,
    /// Lock only: frames after the first lock whose phase was not Locked.
    pub frames_out_of_lock: Option<usize>,
    /// The factor applied to the GPR's sigma (`--sigma-scale`; robots: the gpr pose's model;
    /// with `input-noise`, where the model has no measurement sigma).
    pub sigma_scale: f64,
    /// `--sigma-scale` as given (`auto`, `input-noise` or the factor).
    pub sigma_mode: String,
    /// The controller's depth filter: `cv` or `imm` (`--filter`).
    pub filter: &'static str,
    /// What fed the controller (`--estimator`).
    pub estimator: zfocus::hybrid::Estimator,
    /// Robots: the gpr estimator's pose model.
    pub gpr_pose: Option<String>,
    /// Robots: poses whose GPR was calibrated during the run.
    pub calibrated_poses: Vec<String>,
    /// Robots: frames whose CNN pose had no GPR (no increment sent).
    pub frames_without_gpr: usize,
    /// Frames whose GPR depth lay outside its model's calibration: the estimator could not
    /// see (`status` `out_of_range` in `--out` with the gpr estimator).
    pub frames_out_of_range: usize,
    /// Robots: increments dropped by `--increment-gate`.
    pub increments_gated: usize,
    /// `--compare`: the three estimators replayed through the filter on the same frames.
    pub compare: Option<Vec<zfocus::hybrid::EstimatorFigures>>,
    /// `--compare`: RMS of (GPR increment - true change) / its sigma (1: the sigma is right).
    pub increment_z_rms: Option<f64>,
    /// `--latency`: where each frame's time went, stage by stage.
    pub latency: Option<zfocus::latency::LatencyReport>,
}

/// The lock tuning `--offload-band-um` / `--offload-speed-um-per-s` ask for (the other
/// fields the controller's defaults), or None to leave the controller's.
pub(crate) fn offload_tuning(a: &TrackArgs) -> anyhow::Result<Option<zfocus_protocol::LockTuning>> {
    let Some(band) = a.offload_band_um else {
        if a.offload_speed_um_per_s.is_some() {
            bail!("--offload-speed-um-per-s needs --offload-band-um (0 turns offload off)");
        }
        return Ok(None);
    };
    if !(band.is_finite() && (0.0..50.0).contains(&band)) {
        bail!("--offload-band-um {band} must lie in 0..50 um (below half the piezo's 100 um; 0 turns offload off)");
    }
    let speed = a.offload_speed_um_per_s.unwrap_or(50.0);
    if !(speed.is_finite() && speed > 0.0 && speed <= 2_900.0) {
        bail!("--offload-speed-um-per-s {speed} must be above 0 and at most the manipulator's 2900 um/s");
    }
    Ok(Some(zfocus_protocol::LockTuning {
        offload_band_nm: (band * 1000.0).round() as u32,
        offload_speed_nm_per_s: ((speed * 1000.0).round() as u32).max(1),
        ..zfocus_firmware::default_lock_tuning()
    }))
}

/// Farthest an object may travel under `track --sim --lock`, um: half the manipulator's
/// 25 mm, less a margin for the piezo's share.
const MAX_LOCK_TRAVEL_UM: f64 = 12_000.0;

/// Longest `--busy-poll-us`: 10 ms, far beyond any answer, so that a typo cannot keep a
/// core busy for seconds per request.
const MAX_BUSY_POLL_US: u32 = 10_000;

/// Runs `zfocus track`; returns the exit code.
pub fn main_track(args: TrackArgs, usage: u8) -> ExitCode {
    let mut args = args.resolved();
    if let Err(e) = args
        .rig
        .apply_rig_file(args.sim)
        .and_then(|()| validate_track(&args))
    {
        print_error(&format!("{e:#}"), args.json);
        return ExitCode::from(usage);
    }
    match run_track(&args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            print_error(&format!("{e:#}"), args.json);
            ExitCode::FAILURE
        }
    }
}

fn validate_track(a: &TrackArgs) -> anyhow::Result<()> {
    if a.busy_poll_us > MAX_BUSY_POLL_US {
        bail!(
            "--busy-poll-us {} is too long: at most {MAX_BUSY_POLL_US} (a reply takes tens to hundreds of us)",
            a.busy_poll_us
        );
    }
    if a.busy_poll_us > 0 && a.rig.vendor() {
        bail!("--busy-poll-us is for the zfocus controller's link (--sim or --port); the vendor controllers' links do not busy-poll");
    }
    if a.rig.vendor() && (a.rig.port.is_some() || a.sim) {
        bail!("--piezo and --manipulator name vendor controllers; they exclude --sim and --port");
    }
    if a.rig.camera.is_some() && a.rig.port.is_none() && !a.rig.vendor() {
        bail!("--camera is the live camera of a real rig: it needs --port PATH (or --piezo)");
    }
    if a.rig.port.is_some() || a.rig.vendor() {
        return live::validate(a);
    }
    if !a.sim {
        bail!("track needs a rig: --sim (the simulated one) or --port PATH --camera gige[:ID] (a controller and a live camera)");
    }
    if a.rig.camera.is_some() || a.rig.genicam.any() {
        bail!(crate::cli::common::genicam::SETTINGS_ARE_LIVE);
    }
    if a.latency && a.family {
        bail!("--latency reports one run's stages; it does not go with --family");
    }
    if a.report.is_some() && a.family {
        bail!("--report plots one run; with --family, --out DIR writes each trajectory's trace");
    }
    let robot = a.scene.starts_with("robot");
    if !(robot || a.scene.starts_with("platform")) {
        bail!("--scene {}: track follows the platforms (platform-a, platform-b) and the robots (robot-a, robot-b); the pipette rides the manipulator (see `zfocus servo`)", a.scene);
    }
    let kind: zfocus::hybrid::Estimator = a.estimator.into();
    if !robot && (kind.needs_cnn() || a.cnn.compare) {
        bail!(
            "--estimator {kind}{}: there is no CNN for {} (models/ has the robots' and the pipette's); use --estimator gpr on a platform, or --scene robot-a",
            if a.cnn.compare { " / --compare" } else { "" },
            a.scene
        );
    }
    if !robot {
        for (flag, set) in [
            ("--gpr-set", a.gpr_set.is_some()),
            ("--gpr-pose", a.gpr_pose.is_some()),
            ("--cnn-model", a.cnn.cnn_model.is_some()),
            ("--pitch-deg", a.pitch_deg != 0.0),
            ("--roll-deg", a.roll_deg != 0.0),
        ] {
            if set {
                bail!(
                    "{flag} is for the robots (robot-a, robot-b), not {}",
                    a.scene
                );
            }
        }
    }
    if robot && a.model.is_some() {
        bail!("--model is the platforms' single GPR; a robot's GPRs are pose-keyed: use --gpr-set SET");
    }
    if robot {
        for (flag, v) in [("--pitch-deg", a.pitch_deg), ("--roll-deg", a.roll_deg)] {
            if !(v.is_finite() && v.abs() <= 25.0) {
                bail!("{flag} {v}: the robots' CNN knows poses within +-20 degrees (classes 10 degrees wide); keep |{flag}| <= 25");
            }
        }
        if let Some(p) = &a.cnn.cnn_model {
            if !p.is_file() {
                bail!("--cnn-model {}: no such file", p.display());
            }
        }
    }
    for (flag, v) in [
        ("--amplitude-um", a.amplitude_um),
        ("--period-s", a.period_s),
        ("--duration-s", a.duration_s),
        ("--fps", a.fps),
    ] {
        if !(v.is_finite() && v > 0.0) {
            bail!("{flag} {v} must be a positive number");
        }
    }
    zfocus::hybrid::SigmaScale::parse(a.sigma_scale())?;
    if !(a.corrupt.is_finite() && (0.0..0.2).contains(&a.corrupt)) {
        bail!("--corrupt {} must be a fraction in 0..0.2", a.corrupt);
    }
    if !(a.latency_ms.is_finite() && (0.0..1000.0 / a.fps).contains(&a.latency_ms)) {
        bail!(
            "--latency-ms {} must be >= 0 and shorter than a frame ({:.1} ms)",
            a.latency_ms,
            1000.0 / a.fps
        );
    }
    let frames = a.duration_s * a.fps;
    if frames > 100_000.0 {
        bail!("{frames} frames is too many: shorten --duration-s or lower --fps");
    }
    offload_tuning(a)?;
    let ramp = a.trajectory == crate::cli::common::TrajectoryArg::Ramp;
    if ramp {
        if !(a.rate_um_per_s.is_finite() && a.rate_um_per_s > 0.0) {
            bail!(
                "--rate-um-per-s {} must be a positive number",
                a.rate_um_per_s
            );
        }
        if a.hold_s.is_nan() || a.hold_s < 0.0 {
            bail!(
                "--hold-s {} must be >= 0 s (inf: the object climbs and stops)",
                a.hold_s
            );
        }
        if a.steps_um.is_some() {
            bail!("--steps-um replaces --trajectory; give one of them");
        }
    }
    if let Some(step) = a.steps_um {
        if !(step.is_finite() && step != 0.0 && step.abs() <= 10.0) {
            bail!("--steps-um {step} must be a non-zero height within +-10 um");
        }
    }
    // The farthest the motion itself goes from focus: a square wave between --start-um and
    // --start-um + UM, a still object at --start-um, the rest --amplitude-um about it.
    let excursion = match (a.steps_um, a.trajectory) {
        (Some(step), _) => a.start_um.abs().max((a.start_um + step).abs()),
        (None, crate::cli::common::TrajectoryArg::Static) => a.start_um.abs(),
        (None, _) => a.start_um.abs() + a.amplitude_um,
    };
    let reach = excursion + a.drift_um_per_s.abs() * a.duration_s;
    let limit = if robot { 4.5 } else { 3.0 };
    if !a.lock && reach > limit {
        bail!("the object would reach {reach:.2} um of defocus; the calibration covers +-{} um, so keep its reach (|--start-um| + amplitude; with --steps-um, the farther of --start-um and --start-um + UM) + |drift| x duration <= {limit} (or use --lock)", if robot { 5 } else { 3 });
    }
    // The lock follows with the piezo (100 um) and hands large motion over to the
    // manipulator (25 mm, parked at mid-travel by the rig's boot).
    if a.lock && reach > MAX_LOCK_TRAVEL_UM {
        bail!("the object would travel {reach:.0} um; the lock follows it with the piezo and the manipulator it rides on (25 mm, parked at mid-travel), so keep |--start-um| + amplitude + |drift| x duration <= {MAX_LOCK_TRAVEL_UM:.0} um");
    }
    let inputs = [
        a.model.as_deref(),
        a.gpr_set.as_deref(),
        a.cnn.cnn_model.as_deref(),
    ];
    let mut outputs = Outputs::new(a.force).inputs(inputs.into_iter().flatten());
    match &a.out {
        Some(dir) if a.family => {
            outputs.check_files_in(dir, family::file_names(a.lock).iter().map(String::as_str))?
        }
        Some(out) => outputs.check_file(out)?,
        None => {}
    }
    if let Some(dir) = &a.report {
        outputs.check_files_in(dir, report_files(TRACE_REPORT).iter().map(String::as_str))?;
    }
    Ok(())
}

/// The platforms' GPR: `--model FILE`, or a calibration sweep of the rig's piezo over +-3
/// um in 0.01 um steps with four features and 5-fold cross-validation.
fn platform_model(a: &TrackArgs) -> anyhow::Result<zfocus::depth::DepthModel> {
    let bar = crate::cli::common::progress(601, "sweep");
    let model =
        crate::cli::common::estimator::platform_model(a.model.as_deref(), &a.scene, a.seed, |_| {
            bar.inc(1)
        });
    bar.finish_and_clear();
    model
}

/// `set` with every model's fast variances prepared when `fast` (long runs).
fn prepare(set: zfocus::depth::ModelSet, fast: bool) -> anyhow::Result<zfocus::depth::ModelSet> {
    if !fast {
        return Ok(set);
    }
    let mut out = zfocus::depth::ModelSet::new();
    for pose in set.poses() {
        let mut m = set.get(pose)?.clone();
        m.prepare_fast_variance()?;
        out.insert(pose, m)?;
    }
    Ok(out)
}

fn run_track(a: &TrackArgs) -> anyhow::Result<()> {
    if a.rig.port.is_some() || a.rig.vendor() {
        return live::run(a);
    }
    if a.family {
        return family::run(a);
    }
    track_once(a, None, false).map(|_| ())
}

/// One tracking run as `track` does it; `model` replaces the platform calibration, `quiet`
/// prints nothing (the family prints its own table).
pub(crate) fn track_once(
    a: &TrackArgs,
    model: Option<&zfocus::depth::DepthModel>,
    quiet: bool,
) -> anyhow::Result<TrackSummary> {
    use zfocus::calibrate::Region;
    use zfocus::depth::ModelSet;
    use zfocus::frames::Pose;
    use zfocus::hybrid::{
        Calibrator, Estimator, EstimatorConfig, HybridEstimator, PoseKey, SigmaScale,
    };
    use zfocus::sim::camera::{renderer_for, Mount, RigStage, SimCamera, SimCameraConfig};
    use zfocus::sim::{RandomWalk, Scene, Trajectory};
    use zfocus::sim::{SimConfig, SimSession};
    use zfocus::track::TrackOptions;
    use zfocus::{Axis, Stage as _};

    let scene = Scene::by_name(&a.scene)?;
    let robot = scene.takes_pose();
    let kind: Estimator = a.estimator.into();
    let sigma_cfg = SigmaScale::parse(a.sigma_scale())?;
    let mut estimators = vec![kind];
    if a.cnn.compare {
        estimators = Estimator::ALL.to_vec();
    }
    let classifier = if estimators.iter().any(|e| e.needs_cnn()) {
        let path = crate::cli::common::estimator::cnn_path(&a.cnn, Some(&a.scene))?;
        let c = crate::cli::common::estimator::load_cnn(&path, a.cnn.backend)?;
        if !a.json {
            eprintln!("backend: {}", c.backend().describe());
        }
        Some(c)
    } else {
        None
    };
    let nominal = PoseKey::nearest(a.pitch_deg, a.roll_deg, 10.0);
    let (set, gpr_pose, calibrator): (ModelSet, String, Option<Calibrator>) = if robot {
        let set = match &a.gpr_set {
            Some(p) if p.exists() => {
                crate::cli::common::estimator::read_gpr_set(p, &nominal.label())?
            }
            _ => ModelSet::new(),
        };
        let scene_name = a.scene.clone();
        let quiet = a.json;
        let cal: Calibrator = Box::new(move |key: PoseKey| {
            if !quiet {
                eprintln!(
                    "calibrating the GPR for pose {key} (few-shot sweep on the simulated rig)"
                );
            }
            // The sweep's noise seed depends on the pose alone, so a cached set is the same
            // whichever run calibrated a pose first.
            let seed = 1000
                + 1000 * u64::from((key.pitch_deg + 90).unsigned_abs())
                + u64::from((key.roll_deg + 90).unsigned_abs());
            crate::cli::common::estimator::calibrate_robot_pose(&scene_name, key, seed)
                .map_err(|e| e.into())
        });
        let pose = a.gpr_pose.clone().unwrap_or_else(|| nominal.label());
        (set, pose, Some(cal))
    } else {
        let model = match model {
            Some(m) => m.clone(),
            None => platform_model(a)?,
        };
        let mut set = ModelSet::new();
        set.insert("platform", model)?;
        (set, "platform".to_owned(), None)
    };
    let fast = a.duration_s * a.fps >= 1000.0;
    let mut est = HybridEstimator::new(
        EstimatorConfig {
            estimators: estimators.clone(),
            cnn_depth: a.cnn.cnn_depth.into(),
            sigma_scale: sigma_cfg,
            increment_sigma_scale: a.cnn.increment_sigma_scale,
            increment_gate: a.cnn.increment_gate.0,
            gpr_pose: Some(gpr_pose.clone()),
            region: Region::Whole,
        },
        classifier,
        prepare(set, fast)?,
        calibrator,
    )?;
    // Before the rig starts and anything moves: the CNN and the GPRs must suit this
    // camera's frames (size, scene) and the CNN be a pose model.
    est.check_fits(&zfocus::sim::camera::frame_spec_of(&scene))
        .context("the models do not suit the simulated camera")?;
    let sigma_scale = est
        .models()
        .get(&gpr_pose)
        .map_or(1.0, |m| sigma_cfg.for_model(m));
    if matches!(sigma_cfg, SigmaScale::Auto | SigmaScale::InputNoise)
        && !robot
        && est
            .models()
            .get(&gpr_pose)
            .ok()
            .and_then(|m| m.cross_validation())
            .and_then(|c| c.residual_over_sigma)
            .is_none()
        && !a.json
    {
        eprintln!("note: the model has no cross-validated sigma calibration (calibrated with --folds 0 or by an older zfocus): sending the GPR's sigma unscaled");
    }

    let renderer = renderer_for(scene).context("cannot set up the simulated camera")?;
    // Only the host spins: the simulated controller sleeps until the bytes come, as a
    // spinning rig thread would take a core from the host's measures and the camera
    // (its p99 went from 0.5 to 2.2 ms when both spun).
    let busy_poll = std::time::Duration::from_micros(a.busy_poll_us.into());
    let config = SimConfig {
        seed: a.seed,
        link_faults: zfocus::sim::LinkFaults::both(zfocus::sim::FaultRates {
            corrupt: a.corrupt,
            ..zfocus::sim::FaultRates::NONE
        }),
        ..SimConfig::stepped()
    };
    let sim = SimSession::spawn(config).context("cannot start the simulated rig")?;
    let rig = sim.rig();
    // The simulated controller answers in microseconds of wall time (its clock stands
    // still meanwhile), so a lost frame is retried quickly. With 1 % of bytes corrupted an
    // 80 B focus-state reply arrives damaged 55 % of the time: 10 tries would fail one
    // request in 400 (0.55^10), 40 tries one in 10^10.
    let mut stage = sim
        .stage_with(zfocus::LinkConfig {
            busy_poll,
            ..zfocus::LinkConfig::with(std::time::Duration::from_millis(20), 40)
        })
        .context("cannot open the rig's port")?;
    if let Some(t) = requested_tuning(a.process_noise, &a.filter_model, a.lock)? {
        stage.set_filter_tuning(t)?;
    }
    if let Some(t) = offload_tuning(a)? {
        stage.set_lock_tuning(t)?;
    }
    const CENTRE_UM: f64 = 50.0;
    stage.move_to(Axis::Piezo, CENTRE_UM)?;
    stage.pause(std::time::Duration::from_millis(200))?;
    let n = (a.duration_s * a.fps).round() as usize;
    let centre = a.start_um;
    let base = match a.trajectory {
        _ if a.steps_um.is_some() => Trajectory::Steps {
            low_um: centre,
            step_um: a.steps_um.unwrap_or(0.5),
            period_s: a.period_s,
        },
        crate::cli::common::TrajectoryArg::Static => Trajectory::Static { z_um: centre },
        crate::cli::common::TrajectoryArg::Ramp => Trajectory::Ramp {
            start_um: centre,
            amplitude_um: a.amplitude_um,
            rate_um_per_s: a.rate_um_per_s,
            hold_s: a.hold_s,
        },
        crate::cli::common::TrajectoryArg::Sine => Trajectory::Sine {
            center_um: centre,
            amplitude_um: a.amplitude_um,
            period_s: a.period_s,
        },
        crate::cli::common::TrajectoryArg::Triangle => Trajectory::Triangle {
            center_um: centre,
            amplitude_um: a.amplitude_um,
            period_s: a.period_s,
        },
        crate::cli::common::TrajectoryArg::RandomWalk => Trajectory::RandomWalk(RandomWalk::new(
            centre,
            a.rms_step_um,
            1.0 / a.fps,
            (centre - a.amplitude_um, centre + a.amplitude_um),
            a.duration_s,
            a.seed,
        )?),
    };
    let object = base.with_drift(a.drift_um_per_s);
    // The platform rides on the piezo, and the piezo on the manipulator's z (the lock hands
    // large motion over to it); the manipulator counts from where the rig parked it.
    let manipulator_ref_um = rig
        .try_truth()
        .context("cannot read the rig's manipulator")?
        .manipulator_nm
        / 1000.0;
    let mut camera = SimCamera::new(
        renderer,
        RigStage::new(rig),
        SimCameraConfig {
            object,
            focal_plane_z_um: CENTRE_UM,
            mount: Mount::Stacked { manipulator_ref_um },
            pose: robot.then_some(Pose {
                pitch_deg: a.pitch_deg,
                roll_deg: a.roll_deg,
                yaw_deg: 0.0,
            }),
            fps: a.fps,
            frames: Some(n),
            seed: a.seed,
        },
    );
    // --latency: each frame's host timings, and the controller's record of it, read
    // after the next frame (by then the DAC write toward the lock's target has happened,
    // with the measurement or at the piezo's next update tick).
    let mut timed: Vec<(
        zfocus::track::FrameTimings,
        Option<zfocus_firmware::LoopTrace>,
    )> = Vec::with_capacity(if a.latency { n } else { 0 });
    let mut trace_error = None;
    let each = |step: &zfocus::track::TrackStep| {
        if !a.latency {
            return;
        }
        match rig.loop_traces() {
            Ok(traces) => {
                if let Some(last) = timed.last_mut() {
                    last.1 = traces
                        .into_iter()
                        .flatten()
                        .find(|t| t.frame_time_us == last.0.frame_time_us);
                }
            }
            Err(e) => trace_error = Some(e),
        }
        timed.push((step.timings, None));
    };
    let tracked = zfocus::track::track_with(
        &mut stage,
        &mut camera,
        &mut est,
        &TrackOptions {
            estimator: kind,
            frames: n,
            lock_target_um: a.lock.then_some(a.target_um),
            latency: std::time::Duration::from_micros((a.latency_ms * 1000.0).round() as u64),
            keep_estimates: a.cnn.compare,
        },
        each,
    )?;
    if let Some(e) = trace_error {
        return Err(e).context("cannot read the simulated controller's stage times");
    }
    drop(camera);
    drop(stage);
    if let (Some(p), false) = (&a.gpr_set, est.calibrated().is_empty()) {
        write_file(p, &est.models().to_json()?)?;
    }
    let rows = &tracked.rows;
    let truth: Vec<f64> = rows.iter().map(|r| r.truth_um).collect();
    let compared = a.cnn.compare.then(|| {
        let t = requested_tuning(a.process_noise, &a.filter_model, a.lock)
            .map(|t| t.unwrap_or_else(zfocus_firmware::default_filter_tuning));
        t.map(|t| zfocus::hybrid::compare(&Estimator::ALL, &tracked.run, &truth, t))
    });
    let compared = compared.transpose()?;
    let raw_rmse = tracked.raw_rmse_um();
    let fused_rmse = tracked.fused_rmse_um();
    let settled_rmse = tracked.settled_rmse_um();
    let fs = &tracked.final_state;
    let summary = TrackSummary {
        frames: rows.len(),
        raw_rmse_um: raw_rmse,
        fused_rmse_um: fused_rmse,
        fused_over_raw: fused_rmse.map(|f| f / raw_rmse),
        settled_rmse_um: settled_rmse,
        settled_over_raw: settled_rmse.map(|f| f / raw_rmse),
        reversed: tracked.reversed,
        accepted: fs.accepted,
        outliers: fs.outliers,
        invalid: fs.invalid,
        reacquisitions: fs.reacquisitions,
        longest_rejection_run: tracked.longest_rejection_run,
        lock_rms_residual_um: a
            .lock
            .then(|| tracked.lock_residual_um(a.target_um))
            .filter(|v| v.is_finite()),
        frames_to_lock: if a.lock { tracked.frames_to_lock } else { None },
        lock_losses: a.lock.then_some(tracked.lock_losses),
        lost_reasons: tracked.lost_reasons.clone(),
        retries: tracked.retries,
        handovers: a.lock.then(|| {
            let each = tracked.handovers(a.target_um, HANDOVER_WINDOW_S);
            let worst = |f: fn(&zfocus::track::Handover) -> f64| {
                each.iter()
                    .map(f)
                    .filter(|v| v.is_finite())
                    .reduce(f64::max)
            };
            HandoverFigures {
                count: each.len(),
                worst_residual_rms_um: worst(|h| h.residual_rms_um),
                worst_residual_peak_um: worst(|h| h.residual_peak_um),
                each: each
                    .iter()
                    .map(|h| HandoverRow {
                        time_s: h.time_s,
                        residual_rms_um: h.residual_rms_um,
                        residual_peak_um: h.residual_peak_um,
                    })
                    .collect(),
            }
        }),
        manipulator_travel_um: a.lock.then(|| tracked.manipulator_travel_um()),
        saturated_s: a.lock.then(|| tracked.saturated_frames as f64 / a.fps),
        saturations: a.lock.then_some(tracked.saturations),
        frames_out_of_lock: a.lock.then_some(tracked.frames_out_of_lock),
        sigma_scale,
        sigma_mode: a.sigma_scale().to_owned(),
        filter: match a.filter_model.resolved(a.lock, a.process_noise.is_some()) {
            FilterModel::Imm => "imm",
            _ => "cv",
        },
        estimator: kind,
        gpr_pose: robot.then(|| gpr_pose.clone()),
        calibrated_poses: est.calibrated().iter().map(|k| k.label()).collect(),
        frames_without_gpr: est.frames_without_gpr(),
        frames_out_of_range: est.frames_out_of_range(),
        increments_gated: est.increments_gated(),
        compare: compared.clone(),
        increment_z_rms: zfocus::hybrid::increment_z_rms(&tracked.run, &truth),
        latency: a
            .latency
            .then(|| zfocus::latency::LatencyReport::new(&timed)),
    };
    // The trace is written with or without `quiet` (the family's --out DIR).
    let mut written = Vec::new();
    if let Some(out) = &a.out {
        use std::fmt::Write as _;
        let mut s = String::from(
            "frame,time_s,truth_um,raw_um,raw_sigma_um,fused_um,fused_sigma_um,piezo_um,status,lock,manipulator_um,settled_um\n",
        );
        for r in rows {
            let _ = writeln!(
                s,
                "{},{},{},{},{},{},{},{},{},{},{},{}",
                r.frame,
                r.time_s,
                r.truth_um,
                r.raw_um,
                r.raw_sigma_um,
                opt(r.fused_um),
                opt(r.fused_sigma_um),
                r.piezo_um,
                r.status,
                r.lock,
                r.manipulator_um,
                opt(r.settled_um)
            );
        }
        write_file(out, &s)?;
        written.push(out.display().to_string());
    }
    if quiet {
        return Ok(summary);
    }
    if let Some(dir) = &a.report {
        let trace: Vec<TraceRow> = rows
            .iter()
            .map(|r| TraceRow {
                time_s: r.time_s,
                truth_um: Some(r.truth_um),
                raw_um: r.raw_um,
                fused_um: r.fused_um,
                fused_sigma_um: r.fused_sigma_um,
                settled_um: r.settled_um,
            })
            .collect();
        for p in trace_plots(dir, &trace)? {
            written.push(p.display().to_string());
        }
        if a.lock {
            let m0 = rows.first().map_or(f64::NAN, |r| r.manipulator_um);
            let moved = rows.iter().any(|r| (r.manipulator_um - m0).abs() > 1e-6);
            let chart = if moved {
                // The drive is piezo + manipulator travel: show each axis.
                Chart::new(
                    "Piezo and manipulator under the focus lock",
                    "time (s)",
                    "position (um)",
                    vec![
                        Series::line(
                            "piezo (true, at exposure)",
                            rows.iter()
                                .map(|r| (r.time_s, r.piezo_um - (r.manipulator_um - m0)))
                                .collect(),
                        ),
                        Series::line(
                            "manipulator travel since the start",
                            rows.iter()
                                .map(|r| (r.time_s, r.manipulator_um - m0))
                                .collect(),
                        ),
                        Series::line(
                            "both (the focus drive)",
                            rows.iter().map(|r| (r.time_s, r.piezo_um)).collect(),
                        ),
                    ],
                )
            } else {
                Chart::new(
                    "Piezo under the focus lock",
                    "time (s)",
                    "piezo position (um)",
                    vec![Series::line(
                        "piezo (true, at exposure)",
                        rows.iter().map(|r| (r.time_s, r.piezo_um)).collect(),
                    )],
                )
            };
            for p in chart.write(dir, "piezo_vs_time")? {
                written.push(p.display().to_string());
            }
        }
    }
    if a.json {
        println!(
            "{}",
            json!({
                "scene": a.scene, "lock": a.lock,
                "args": {"seed": a.seed, "pitch_deg": a.pitch_deg, "roll_deg": a.roll_deg,
                         "trajectory": format!("{:?}", a.trajectory), "amplitude_um": a.amplitude_um,
                         "period_s": a.period_s, "duration_s": a.duration_s, "fps": a.fps},
                "summary": summary, "written": written
            })
        );
    } else {
        use crate::cli::common::TrajectoryArg;
        let motion = match (a.steps_um, a.trajectory) {
            (Some(step), _) => format!(
                "steps of {step:+} um from {} um every {} s",
                a.start_um,
                a.period_s / 2.0
            ),
            (None, TrajectoryArg::Static) => format!("still at {} um", a.start_um),
            (None, TrajectoryArg::RandomWalk) => {
                format!(
                    "random walk {} um/frame within {} +- {} um",
                    a.rms_step_um, a.start_um, a.amplitude_um
                )
            }
            (None, t) => format!("{t:?}, {} um, {} s", a.amplitude_um, a.period_s),
        };
        println!(
            "tracked {} frames of {} ({motion}) at {} frames/s{}",
            summary.frames,
            a.scene,
            a.fps,
            if a.lock { ", focus lock on" } else { "" }
        );
        println!(
            "  RMSE against truth: raw {:.4} um, fused {} ({} accepted, {} outliers, {} invalid, {} re-acquisitions, longest run of rejections {})",
            summary.raw_rmse_um,
            summary.fused_rmse_um.map_or("-".into(), |f| format!(
                "{f:.4} um, {:.2} x raw",
                f / raw_rmse
            )),
            summary.accepted,
            summary.outliers,
            summary.invalid,
            summary.reacquisitions,
            summary.longest_rejection_run
        );
        if summary.frames_out_of_range > 0 {
            println!(
                "  {} of {} frames beyond the model's calibration: their depths went out untrusted",
                summary.frames_out_of_range, summary.frames
            );
        }
        if let Some(st) = summary.settled_rmse_um.filter(|_| summary.reversed > 0) {
            println!(
                "  settled, a frame late (rejected or out-of-range frames the next estimate confirmed: {}): {st:.4} um, {:.2} x raw",
                summary.reversed,
                st / raw_rmse
            );
        }
        if a.sigma_scale() == "input-noise" {
            println!(
                "  estimator {kind}; measurement sigma: the model's input-noise sigma (GPR sigma x {:.3} where it has none)",
                summary.sigma_scale
            );
        } else {
            println!(
                "  estimator {}; measurement sigma: GPR sigma x {:.3} (--sigma-scale {})",
                kind,
                summary.sigma_scale,
                a.sigma_scale()
            );
        }
        if let Some(figs) = &summary.compare {
            println!("  the three estimators on these frames, through the controller's filter:");
            crate::cli::common::estimator::print_compare(figs);
            if let Some(z) = summary.increment_z_rms {
                println!("  GPR increments: RMS of (error / sigma) {z:.2} (1 = sigma right)");
            }
        }
        if a.lock {
            println!(
                "  lock: {} frames to lock, residual defocus RMS {} after, {} losses{}, {} frames out of Locked after the first lock",
                summary
                    .frames_to_lock
                    .map_or("never".into(), |f| f.to_string()),
                summary
                    .lock_rms_residual_um
                    .map_or("-".into(), |v| format!("{v:.4} um")),
                tracked.lock_losses,
                if summary.lost_reasons.is_empty() {
                    String::new()
                } else {
                    format!(" ({})", summary.lost_reasons.join(", "))
                },
                tracked.frames_out_of_lock
            );
            if let Some(h) = summary.handovers.as_ref().filter(|h| h.count > 0) {
                println!(
                    "  handovers to the manipulator: {} (worst within 1 s: RMS {} , peak {}), manipulator travel {:.1} um",
                    h.count,
                    h.worst_residual_rms_um.map_or("-".into(), |v| format!("{v:.4} um")),
                    h.worst_residual_peak_um.map_or("-".into(), |v| format!("{v:.4} um")),
                    summary.manipulator_travel_um.unwrap_or(0.0)
                );
            }
            if let Some(n) = summary.saturations.filter(|n| *n > 0) {
                println!(
                    "  saturated {n} times, {:.2} s in all: the object was beyond the piezo's reach and the manipulator could not take over",
                    summary.saturated_s.unwrap_or(0.0)
                );
            }
        }
        if let Some(l) = &summary.latency {
            println!("  latency, frame available -> piezo command applied, per stage:");
            println!("{}", l.table());
        }
        for w in &written {
            println!("wrote {w}");
        }
    }
    Ok(summary)
}
