//! `zfocus demo`: the whole story on the simulated rig in one run (issue 7): calibrate
//! the GPR on platform-a, single-shot autofocus beside brent and zstack from 3 um off,
//! the focus lock on a drifting platform for 20 s, and the pipette servoed from +110 um.
//! It prints a table as it goes and writes a report folder. The pieces live in
//! [`zfocus::autofocus`] and [`zfocus::servo`]; this file sequences and reports.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{bail, Context as _};
use clap::Args;
use serde_json::json;

use zfocus::autofocus::calibration::{calibrate_sweep, SweepOptions};
use zfocus::autofocus::lock::{hold, HoldRow};
use zfocus::autofocus::{
    run, BrentOptions, DepthEstimator, Focuser, FocuserConfig, Outcome, SingleShotOptions,
    Strategy, ZStackOptions,
};
use zfocus::cnn::BackendChoice;
use zfocus::cnn::{Classifier, ModelSource};
use zfocus::report::{Chart, Series};
use zfocus::servo::{ServoOptions, ServoOutcome};
use zfocus::sim::rig::{RigCamera, RigCameraConfig};
use zfocus::sim::servo::RigServoPlan;
use zfocus::sim::DeviceKind;
use zfocus::{Axis, AxisSelect};

use crate::cli::common::run_command;

/// `long_about` of `zfocus demo`.
pub const DEMO_ABOUT: &str = "\
The whole system on the simulated rig (the real controller firmware on simulated
peripherals behind a pseudo-terminal, and the physically based camera), in one run:

1. calibrate the GPR depth model on platform-a from a piezo sweep (+-3 um, 0.02 um);
2. autofocus from 3 um off focus: single-shot beside Micro-Manager's brent and zstack
   searches, from the same start;
3. the controller's focus lock on a platform drifting 1 um each way over 20 s
   (a triangle, 0.2 um/s), for 20 s at 20 frames/s;
4. a micropipette's tip servoed from 110 um above focus into the focal plane with the
   depth classifier (--model) and a fine search on a tip-centred region.

It prints a table as it goes and writes --out (default demo-report/): summary.json,
autofocus.csv, lock.csv, servo.csv and plots (PNG and SVG) of each part.

--emulate pi-e709,mp285: the same on a lab's own stages, emulated byte for byte at
their baud rates: a PI E-709 piezo controller for parts 1-3 and a Sutter MP-285 (or
mpc200) for part 4, driven by the host's drivers, the filter and the lock in the host.

Examples:
  zfocus demo
  zfocus demo --emulate pi-e709,mp285 --out /tmp/zfocus-demo-vendor
  zfocus demo --out /tmp/zfocus-demo --seed 2 --json";

/// `zfocus demo`: the command line.
#[derive(Debug, Clone, Args)]
pub struct DemoArgs {
    /// Run on the simulated rig (the default, and so far the only rig with a camera).
    #[arg(long)]
    pub sim: bool,
    /// Vendor controllers emulated byte for byte instead of the zfocus controller, the
    /// loops then running in the host: pi-e709 (the piezo: parts 1-3), mp285 or mpc200
    /// (the manipulator: part 4), comma-separated, e.g. pi-e709,mp285. An axis not
    /// named stays on the zfocus controller.
    #[arg(long, value_name = "KINDS", value_delimiter = ',')]
    pub emulate: Vec<String>,
    /// The report folder (created if missing); report files already in it are refused
    /// unless --force.
    #[arg(long, value_name = "DIR", default_value = "demo-report")]
    pub out: PathBuf,
    /// Replace the report files of an earlier demo in --out (other files are left alone).
    #[arg(long)]
    pub force: bool,
    /// The pipette depth classifier; default: the shipped models/pipette-depth.onnx,
    /// built into the binary.
    #[arg(long, value_name = "FILE")]
    pub model: Option<PathBuf>,
    /// Inference engine for the classifier.
    #[arg(long, value_enum, default_value = "auto")]
    pub backend: BackendChoice,
    /// Seed of the rig and the camera noise.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Print exactly one JSON object (the summary) instead of the tables.
    #[arg(long)]
    pub json: bool,
}

/// Piezo position at which the platform is in focus, um.
const FOCUS_UM: f64 = 50.0;
/// The autofocus start, um of defocus.
const START_UM: f64 = 3.0;
/// The lock: frames per second and seconds.
const LOCK_FPS: f64 = 20.0;
const LOCK_S: f64 = 20.0;
/// The pipette's start, um above focus.
const SERVO_START_UM: f64 = 110.0;

/// Runs `zfocus demo`; returns the exit code.
pub fn main(args: DemoArgs, usage: u8) -> ExitCode {
    run_command(
        args.json,
        usage,
        || {
            if args.out.as_os_str().is_empty() {
                bail!("--out must name a folder");
            }
            emulated(&args)?;
            let mut names = vec!["summary.json".to_owned()];
            names.extend(["autofocus.csv", "lock.csv", "servo.csv"].map(String::from));
            names.extend(crate::cli::common::report_files(&[
                "autofocus",
                "lock",
                "servo",
            ]));
            let mut outputs = zfocus::outfile::Outputs::new(args.force);
            if let Some(model) = &args.model {
                outputs = outputs.input(model);
            }
            outputs.check_files_in(&args.out, names.iter().map(String::as_str))?;
            // The servo's model, its fit to the pipette camera included, before the first
            // part moves anything.
            crate::cli::common::pipette_model(args.model.clone(), "--model")
        },
        |servo| execute(&args, servo).map(|()| true),
    )
}

/// Prints a line unless the output is JSON.
macro_rules! say {
    ($a:expr, $($t:tt)*) => { if !$a.json { println!($($t)*); } };
}

/// The pipette's focus position on the manipulator, um, and the servo's plan: the
/// library's default options, the floor 150 um below focus, the region offset measured.
const SERVO_FOCUS_UM: f64 = 12_500.0;

/// The emulated devices `--emulate` names: the piezo's and the manipulator's (either
/// `None`: the zfocus controller).
fn emulated(a: &DemoArgs) -> anyhow::Result<(Option<DeviceKind>, Option<DeviceKind>)> {
    let mut kinds = Vec::new();
    for name in &a.emulate {
        let kind = DeviceKind::from_name(name.trim()).ok_or_else(|| {
            anyhow::anyhow!("--emulate {name}: unknown device; expected pi-e709, mp285 or mpc200")
        })?;
        kinds.push(kind);
    }
    if !kinds.is_empty() {
        zfocus::sim::check_devices(&kinds)
            .map_err(|e| anyhow::anyhow!("--emulate {}: {e}", a.emulate.join(",")))?;
    }
    let piezo = kinds.iter().copied().find(|&k| k == DeviceKind::PiE709);
    let manipulator = kinds.iter().copied().find(|&k| k != DeviceKind::PiE709);
    Ok((piezo, manipulator))
}

fn servo_plan(a: &DemoArgs, manipulator: Option<DeviceKind>) -> RigServoPlan {
    RigServoPlan {
        starts_um: vec![SERVO_START_UM],
        focus_at_um: SERVO_FOCUS_UM,
        roi_offset_um: None,
        options: ServoOptions::with_floor(SERVO_FOCUS_UM - 150.0),
        seed: a.seed,
        manipulator,
    }
}

/// Parts 1-3 on the platform: calibration, autofocus, the lock under drift, on `stage`
/// (a zfocus controller, or an emulated PI piezo controller with the loop in the host).
fn platform_parts<S: zfocus::stage::Stage + zfocus::autofocus::FocusLockStage>(
    a: &DemoArgs,
    rig: &zfocus::sim::SimRig,
    stage: &mut S,
) -> anyhow::Result<Platform> {
    use zfocus::sim::{Scene, Trajectory};

    let platform = Scene::by_name("platform-a")?;
    let cam_config = RigCameraConfig {
        focus_um: FOCUS_UM,
        fps: 50.0,
        seed: a.seed,
    };

    // 1. Calibration.
    let t = Instant::now();
    let mut camera = RigCamera::new(rig, platform.clone(), cam_config)?;
    let sweep = SweepOptions {
        focus_um: FOCUS_UM,
        half_range_um: 3.0,
        step_um: 0.02,
        scene: Some("platform-a".into()),
    };
    let model = calibrate_sweep(stage, &mut camera, Axis::Piezo, &sweep)
        .context("calibrating the GPR on platform-a")?;
    let estimator = DepthEstimator::new(model)?;
    let features = estimator.model().features().join(", ");
    say!(
        a,
        "\n1. GPR calibrated on platform-a: 301 frames over +-3 um, features {features} ({:.1} s)",
        t.elapsed().as_secs_f64()
    );

    // 2. Autofocus from 3 um off.
    say!(a, "\n2. autofocus from {START_UM:+} um of defocus");
    say!(
        a,
        "{:<12} {:>7} {:>11} {:>13} {:>9}",
        "strategy",
        "frames",
        "travel um",
        "final |d| um",
        "x frames"
    );
    let strategies = [
        Strategy::SingleShot(SingleShotOptions::default()),
        Strategy::Brent(BrentOptions::default()),
        Strategy::ZStack(ZStackOptions::default()),
    ];
    let fc = FocuserConfig::default();
    let mut outcomes: Vec<Outcome> = Vec::new();
    for s in &strategies {
        stage.move_to(Axis::Piezo, FOCUS_UM + START_UM)?;
        stage.wait_settled(AxisSelect::One(Axis::Piezo), 5.0)?;
        let o = run(stage, &mut camera, Some(&estimator), fc, s)
            .with_context(|| format!("autofocus by {}", s.name()))?;
        let first = outcomes.first().map_or(o.frames, |f| f.frames).max(1);
        say!(
            a,
            "{:<12} {:>7} {:>11.2} {:>13.3} {:>9.1}",
            o.strategy,
            o.frames,
            o.travel_um,
            o.final_defocus_um.map_or(f64::NAN, f64::abs),
            o.frames as f64 / first as f64
        );
        outcomes.push(o);
    }
    drop(camera);

    // 3. The lock on a drifting platform.
    let t = Instant::now();
    stage.move_to(Axis::Piezo, FOCUS_UM)?;
    stage.wait_settled(AxisSelect::One(Axis::Piezo), 5.0)?;
    let drift = Trajectory::triangle(0.0, 1.0, LOCK_S)?;
    let mut camera = RigCamera::moving(
        rig,
        platform,
        RigCameraConfig {
            fps: LOCK_FPS,
            ..cam_config
        },
        drift.clone(),
    )?;
    let frames = (LOCK_S * LOCK_FPS).round() as usize;
    let focuser = Focuser::new(stage, &mut camera, Some(&estimator), fc)?;
    let rows = hold(focuser, 0.0, frames).context("holding the focus lock")?;
    drop(camera);
    let settle_s = 1.0;
    let locked: Vec<&HoldRow> = rows.iter().filter(|r| r.time_s >= settle_s).collect();
    let rms = |v: &mut dyn Iterator<Item = f64>| {
        let (s, n) = v.fold((0.0, 0usize), |(s, n), x| (s + x * x, n + 1));
        (s / n.max(1) as f64).sqrt()
    };
    let lock_rms = rms(&mut locked.iter().filter_map(|r| r.true_defocus_um));
    let drift_rms = rms(&mut locked.iter().map(|r| drift.z_um(r.time_s)));
    let locked_share =
        rows.iter().filter(|r| r.phase == "locked").count() as f64 / rows.len().max(1) as f64;
    say!(
        a,
        "\n3. focus lock, {LOCK_S} s at {LOCK_FPS} frames/s on a platform drifting +-1 um: true defocus RMS {:.3} um (the drift alone: {:.3} um), locked {:.0}% of frames ({:.1} s)",
        lock_rms,
        drift_rms,
        100.0 * locked_share,
        t.elapsed().as_secs_f64()
    );
    Ok(Platform {
        estimator,
        outcomes,
        rows,
        drift,
        lock_rms,
        drift_rms,
        locked_share,
        settle_s,
    })
}

/// What the platform parts (1-3) measured.
struct Platform {
    estimator: DepthEstimator,
    outcomes: Vec<Outcome>,
    rows: Vec<HoldRow>,
    drift: zfocus::sim::Trajectory,
    lock_rms: f64,
    drift_rms: f64,
    locked_share: f64,
    settle_s: f64,
}

fn execute(a: &DemoArgs, servo_model: &ModelSource) -> anyhow::Result<()> {
    use zfocus::sim::{EmulatedSession, SimConfig, SimSession};

    let started = Instant::now();
    std::fs::create_dir_all(&a.out)
        .with_context(|| format!("cannot create the report folder {}", a.out.display()))?;
    let (piezo_device, manipulator_device) = emulated(a)?;
    let config = SimConfig {
        seed: a.seed,
        ..SimConfig::stepped()
    };
    let (p, platform_rig) = match piezo_device {
        None => {
            let sim = SimSession::spawn(config).context("cannot start the simulated rig")?;
            let mut stage = sim.stage().context("cannot open the rig's port")?;
            let on = format!("the zfocus controller on {}", sim.port_path());
            say!(
                a,
                "zfocus demo on the simulated rig ({on}), report in {}",
                a.out.display()
            );
            let p = platform_parts(a, sim.rig(), &mut stage)?;
            drop(stage);
            sim.shutdown();
            (p, on)
        }
        Some(kind) => {
            let sim =
                EmulatedSession::spawn(config, &[kind]).context("cannot start the emulated rig")?;
            let mut stage = sim.stage().context("cannot open the emulated controller")?;
            let on = format!(
                "an emulated {} ({}; filter and lock in the host)",
                kind.name(),
                stage.describe()
            );
            say!(
                a,
                "zfocus demo on the simulated rig with {on}, report in {}",
                a.out.display()
            );
            let p = platform_parts(a, sim.rig(), &mut stage)?;
            drop(stage);
            sim.shutdown();
            (p, on)
        }
    };
    // 4. The pipette.
    let t = Instant::now();
    let mut classifier = Classifier::load_from(servo_model, a.backend)
        .with_context(|| format!("cannot load the depth classifier {servo_model}"))?;
    let backend = classifier.backend().describe();
    let plan = servo_plan(a, manipulator_device);
    let servo_rig = match manipulator_device {
        None => "the zfocus controller".to_owned(),
        Some(kind) => format!("an emulated {} (the servo in the host)", kind.name()),
    };
    let servo = zfocus::sim::servo::run_on_rig(&plan, &mut classifier, |_, _| ())
        .with_context(|| format!("the depth classifier {servo_model}"))?;
    let Some(so) = servo.bench.outcomes.first() else {
        bail!("the servo made no run");
    };
    say!(
        a,
        "\n4. pipette servo from {SERVO_START_UM:+} um on {servo_rig} ({}; region offset {:.1} um, measured):",
        backend,
        servo.roi_offset_um
    );
    say!(
        a,
        "{:>5} {:<7} {:>10} {:>8} {:>12}",
        "frame",
        "phase",
        "class um",
        "conf",
        "tip d um"
    );
    for s in &so.trace {
        say!(
            a,
            "{:>5} {:<7} {:>10} {:>8} {:>12}",
            s.frame,
            s.phase,
            s.class
                .map_or("-".into(), |k| format!("{:+.0}", k.centre_um)),
            s.class
                .map_or("-".into(), |k| format!("{:.2}", k.confidence)),
            s.true_defocus_um.map_or("-".into(), |v| format!("{v:+.2}"))
        );
    }
    say!(
        a,
        "   {} in {} frames: tip defocus {:+.2} um; lowest {:.1} um above the floor ({:.1} s)",
        if so.converged {
            "in focus"
        } else {
            "NOT in focus"
        },
        so.frames,
        so.final_defocus_um.unwrap_or(f64::NAN),
        so.lowest_um - so.floor_um,
        t.elapsed().as_secs_f64()
    );

    // The report.
    let files = write_report(&a.out, &p.outcomes, &p.rows, &p.drift, so)?;
    let summary = json!({
        "seed": a.seed,
        "rig": {"platform": platform_rig, "servo": servo_rig},
        "calibration": {"scene": "platform-a", "frames": 301, "features": p.estimator.model().features()},
        "autofocus": p.outcomes.iter().map(|o| json!({
            "strategy": o.strategy, "frames": o.frames, "travel_um": o.travel_um,
            "final_defocus_um": o.final_defocus_um, "converged": o.converged,
            "elapsed_s": o.elapsed_s})).collect::<Vec<_>>(),
        "lock": {"seconds": LOCK_S, "fps": LOCK_FPS, "frames": p.rows.len(),
                 "true_defocus_rms_um": p.lock_rms, "drift_rms_um": p.drift_rms,
                 "locked_share": p.locked_share, "after_s": p.settle_s},
        "servo": {"start_um": SERVO_START_UM, "converged": so.converged, "frames": so.frames,
                  "final_defocus_um": so.final_defocus_um, "lowest_above_floor_um": so.lowest_um - so.floor_um,
                  "roi_offset_um": servo.roi_offset_um, "backend": backend,
                  "stopped": so.stopped.as_ref().map(ToString::to_string)},
        "wall_s": started.elapsed().as_secs_f64(),
        "files": files.iter().map(|p| p.display().to_string()).collect::<Vec<_>>(),
    });
    let path = a.out.join("summary.json");
    crate::cli::common::write_file(&path, &(serde_json::to_string_pretty(&summary)? + "\n"))?;
    if a.json {
        println!("{summary}");
    } else {
        println!(
            "\ndone in {:.1} s; wrote {} files to {}",
            started.elapsed().as_secs_f64(),
            files.len() + 1,
            a.out.display()
        );
    }
    Ok(())
}

fn write_report(
    dir: &Path,
    outcomes: &[Outcome],
    lock: &[HoldRow],
    drift: &zfocus::sim::Trajectory,
    servo: &ServoOutcome,
) -> anyhow::Result<Vec<PathBuf>> {
    let mut files = Vec::new();
    let opt = |v: Option<f64>| v.map_or(String::new(), |v| format!("{v}"));
    // Autofocus traces.
    let mut csv = String::from("strategy,frame,z_um,score,estimate_um,true_defocus_um\n");
    for o in outcomes {
        for (i, s) in o.trace.iter().enumerate() {
            let _ = writeln!(
                csv,
                "{},{},{},{},{},{}",
                o.strategy,
                i + 1,
                s.z_um,
                s.score,
                opt(s.estimate_um),
                opt(s.true_defocus_um)
            );
        }
    }
    files.push(write(dir, "autofocus.csv", &csv)?);
    let traces = outcomes.iter().map(|o| {
        let points = o.trace.iter().enumerate();
        let points = points.filter_map(|(i, s)| Some(((i + 1) as f64, s.true_defocus_um?)));
        Series::line(o.strategy, points.collect())
    });
    let title = format!("Autofocus from {START_UM:+} um: true defocus at each frame");
    let chart = Chart::new(title, "frame", "true defocus (um)", traces.collect());
    files.extend(chart.write(dir, "autofocus")?);
    // The lock.
    let mut csv =
        String::from("frame,time_s,drift_um,estimate_um,sigma_um,true_defocus_um,piezo_um,phase\n");
    for r in lock {
        let _ = writeln!(
            csv,
            "{},{},{},{},{},{},{},{}",
            r.frame,
            r.time_s,
            drift.z_um(r.time_s),
            r.estimate_um,
            r.sigma_um,
            opt(r.true_defocus_um),
            r.piezo_um,
            r.phase
        );
    }
    files.push(write(dir, "lock.csv", &csv)?);
    let drift_only = lock.iter().map(|r| (r.time_s, drift.z_um(r.time_s)));
    let locked = lock
        .iter()
        .filter_map(|r| Some((r.time_s, r.true_defocus_um?)));
    let estimate = lock.iter().map(|r| (r.time_s, r.estimate_um));
    let series = vec![
        Series::line("drift (defocus without the lock)", drift_only.collect()),
        Series::line("true defocus with the lock", locked.collect()),
        Series::dots("GPR estimate", estimate.collect()),
    ];
    let chart = Chart::new(
        "Focus lock on a drifting platform",
        "time (s)",
        "um",
        series,
    );
    files.extend(chart.write(dir, "lock")?);
    // The servo.
    let mut csv =
        String::from("frame,phase,z_um,class_um,mean_um,confidence,roi_score,true_defocus_um\n");
    for s in &servo.trace {
        let _ = writeln!(
            csv,
            "{},{},{},{},{},{},{},{}",
            s.frame,
            s.phase,
            s.z_um,
            opt(s.class.map(|c| c.centre_um)),
            opt(s.class.map(|c| c.mean_um)),
            opt(s.class.map(|c| c.confidence)),
            opt(s.roi_score),
            opt(s.true_defocus_um)
        );
    }
    files.push(write(dir, "servo.csv", &csv)?);
    let tip = servo.trace.iter();
    let tip = tip.filter_map(|s| Some((s.frame as f64, s.true_defocus_um?)));
    let title = format!("Pipette servo from {SERVO_START_UM:+} um: tip defocus at each frame");
    let series = vec![Series::line("true tip defocus", tip.collect())];
    let chart = Chart::new(title, "frame", "tip defocus (um)", series);
    files.extend(chart.write(dir, "servo")?);
    Ok(files)
}

fn write(dir: &Path, name: &str, text: &str) -> anyhow::Result<PathBuf> {
    let path = dir.join(name);
    crate::cli::common::write_file(&path, text)?;
    Ok(path)
}
