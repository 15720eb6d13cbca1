//! `zfocus autofocus`: one autofocus run, or the benchmark of every strategy, on the
//! simulated rig (issue 7), or one run on a controller with a live camera (`live`,
//! issue 19). The strategies live in [`zfocus::autofocus`]; this file parses,
//! validates, sets the rig up and prints.

mod live;

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{bail, Context as _};
use clap::{Args, ValueEnum};
use serde_json::json;

use zfocus::autofocus::bench::{bench, BenchReport, SUCCESS_UM};
use zfocus::autofocus::calibration::{calibrate_sweep, SweepOptions};
use zfocus::autofocus::{
    check_model, run, BrentOptions, CoarseFineOptions, DepthEstimator, FocuserConfig, LockOptions,
    Outcome, SingleShotOptions, Strategy, ZStackOptions,
};
use zfocus::depth::DepthModel;
use zfocus::sim::rig::{seeded_starts, RigCamera, RigCameraConfig};
use zfocus::vision::FocusMeasure;
use zfocus::{Axis, AxisSelect, Stage as _};

use crate::cli::common::{run_command, BenchArgs};

/// `long_about` of `zfocus autofocus`.
pub const AUTOFOCUS_ABOUT: &str = "\
Bring a static object into focus with the piezo, on the simulated rig, by one of five
strategies, and report frames used, stage travel, time (on the controller's clock and
this host's), the final true defocus and the final focus score.

On a real rig (--port PATH --camera gige[:ID] --model FILE, the `genicam` build): the
controller on the serial port moves the piezo and the live GenICam camera sees the
object; the run starts where the piezo is (focus roughly by eye first), --model is a
GPR calibrated on that camera (`zfocus calibrate --port PATH --camera gige`), and the
true defocus is unknown, so it is reported as unknown (`null` in --json) and success
is the strategy's own rule with the model's in-range estimate at the end. --bench and
--start-um are for the simulated rig. Ctrl-C or SIGTERM stops the piezo (and releases
the lock) and exits 130.

The object starts --start-um of defocus away (defocus = z_object - z_focal_plane;
positive: beyond the focal plane); the piezo is at --focus-at-um + --start-um and the
object is in focus at --focus-at-um (default 50 um, mid-travel).

Strategies:
  zstack       --steps frames evenly over --range-um (default 10 um, 0.5 um apart),
               a Gaussian fitted to the scores, a move to its peak
  brent        Brent's method on the score over start +- range/2 to --tolerance-um
               (Micro-Manager OughtaFocus defaults: 10 um, 1 um)
  coarse-fine  2 um steps (at most 3 each way) then 0.2 um steps (at most 11), each
               pass stopping at the first fall (Micro-Manager JAF)
  single-shot  one frame -> GPR defocus -> one move -> one verifying frame; again only
               while the estimate is beyond --tolerance-um (default 0.05 um)
  lock         the controller's focus lock, fed one GPR depth a frame, until Locked

The searches score frames with --measure (default laplacian_variance, the most nearly
unimodal of the nine on the platforms). Every strategy gets a GPR model: --model FILE
(from `zfocus calibrate`, same scene and frame size) or, without it, a calibration sweep
of the piezo over +-3 um in 0.02 um steps on all nine measures, done first on the same
rig, not counted in the run.

Knowing its limits: every depth estimate says whether its frame lies within the model's
calibration (features inside the calibration's span, the model's uncertainty no more
than 3x its largest in-range value). An estimate outside it is never acted on:
  single-shot, lock  widen the search: frames 0.8 x the model's reach apart (2.4 um),
               alternately above and below the start, up to --search-um each way
               (default 25 um), until one is back in range; then carry on from there
               (the lock engages only then, after one move by the estimate if that
               frame is farther than half the model's reach from focus, and stops
               after 5 frames in a row out of range during the run)
  zstack, brent, coarse-fine  one pass; if the model cannot see where it ended, the
               same widening search and one more pass from there
A run reports success (`converged`) only if the strategy met its own rule (a
bracketed peak for the searches, Locked for the lock) and its last frame lies within
the calibration with an estimate within 0.05 um of focus (--tolerance-um for
single-shot). A run that finds no frame in range stops where it is and says so.

A plan that needs the piezo outside its soft limits (0..100 um) is refused before
anything moves, with the range in the message; so is a --start-um beyond the capture
range (--search-um plus the model's 3 um).

--bench runs every strategy --runs times from the same seeded starts (|d0| <=
--max-start-um) and prints per strategy the success rate (|d| <= 0.1 um), the false
successes (success claimed beyond 0.1 um: must be 0), the runs that could not see, the
capture range (the widest interval of starts around 0 from which every run
succeeded), the median and largest frame count, the median and 90th-percentile final
|error|, and each strategy's frames per single-shot frame.

Examples:
  zfocus autofocus --sim --scene platform-a --start-um 2 --strategy single-shot
  zfocus autofocus --sim --start-um -1.5 --strategy brent --measure tenengrad --json
  zfocus autofocus --sim --scene platform-b --start-um 12 --strategy lock
  zfocus autofocus --sim --bench --runs 20 --seed 7
  zfocus autofocus --sim --bench --runs 40 --max-start-um 20 --scene platform-b
  zfocus autofocus --port /dev/ttyACM0 --camera gige --model model.json --strategy single-shot";

/// The calibration sweep's half range, um, when no --model is given.
const CALIBRATION_HALF_RANGE_UM: f64 = 3.0;

/// A strategy on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum StrategyArg {
    /// Evenly spaced frames and a Gaussian fit.
    Zstack,
    /// Brent's method on the focus score.
    Brent,
    /// A coarse then a fine hill climb.
    CoarseFine,
    /// GPR defocus, one move, one verifying frame.
    SingleShot,
    /// The controller's focus lock.
    Lock,
}

/// `zfocus autofocus`: the command line.
#[derive(Debug, Clone, Args)]
pub struct AutofocusArgs {
    /// Run on the simulated rig.
    #[arg(long, conflicts_with = "port")]
    pub sim: bool,
    /// A real rig: --port PATH --camera gige[:ID] and the camera's settings.
    #[command(flatten)]
    pub rig: crate::cli::common::genicam::LiveRigArgs,
    /// Scene: a static object on the piezo (platform-a, platform-b, robot-a, robot-b).
    #[arg(long, default_value = "platform-a")]
    pub scene: String,
    /// Defocus at the start, um (not with --bench).
    #[arg(long, value_name = "UM", allow_negative_numbers = true)]
    pub start_um: Option<f64>,
    /// The strategy (not with --bench, which runs them all).
    #[arg(long, value_enum)]
    pub strategy: Option<StrategyArg>,
    /// Focus measure the searches score with.
    #[arg(long, default_value = "laplacian_variance")]
    pub measure: String,
    /// A GPR model from `zfocus calibrate` (default: calibrate first on the rig).
    #[arg(long, value_name = "FILE")]
    pub model: Option<PathBuf>,
    /// zstack, brent: length of the searched range, um (default 10).
    #[arg(long, value_name = "UM", allow_negative_numbers = true)]
    pub range_um: Option<f64>,
    /// zstack: spacing of the frames, um (default 0.5).
    #[arg(long, value_name = "UM", allow_negative_numbers = true)]
    pub step_um: Option<f64>,
    /// brent: position tolerance (default 1 um); single-shot: |estimated defocus| accepted (default 0.05 um).
    #[arg(long, value_name = "UM", allow_negative_numbers = true)]
    pub tolerance_um: Option<f64>,
    /// Piezo position at which the object is in focus, um.
    #[arg(
        long,
        value_name = "UM",
        default_value_t = 50.0,
        allow_negative_numbers = true
    )]
    pub focus_at_um: f64,
    /// Camera frame rate, frames/s.
    #[arg(long, default_value_t = 50.0)]
    pub fps: f64,
    /// Seed, benchmark, runs per strategy, JSON.
    #[command(flatten)]
    pub run: BenchArgs,
    /// Benchmark: largest |starting defocus|, um.
    #[arg(long, value_name = "UM", default_value_t = 3.0)]
    pub max_start_um: f64,
    /// How far the widening search looks each way when the depth model cannot see
    /// focus, um (0: no search; a run that cannot see then stops and says so).
    #[arg(
        long,
        value_name = "UM",
        default_value_t = 25.0,
        allow_negative_numbers = true
    )]
    pub search_um: f64,
}

/// What to do, validated.
struct Config {
    scene: zfocus::sim::Scene,
    measure: FocusMeasure,
    /// One run from this start, or the benchmark.
    mode: Mode,
    model: Option<PathBuf>,
    focus_at_um: f64,
    fps: f64,
    seed: u64,
    search_um: f64,
    tolerance_um: f64,
    json: bool,
    /// A controller and a live camera instead of the simulated rig.
    live: Option<live::Live>,
}

enum Mode {
    One {
        start_um: f64,
        strategy: Strategy,
    },
    Bench {
        starts_um: Vec<f64>,
        strategies: Vec<Strategy>,
    },
}

fn strategy(a: &AutofocusArgs, s: StrategyArg) -> Strategy {
    match s {
        StrategyArg::Zstack => {
            let d = ZStackOptions::default();
            Strategy::ZStack(ZStackOptions {
                range_um: a.range_um.unwrap_or(d.range_um),
                step_um: a.step_um.unwrap_or(d.step_um),
            })
        }
        StrategyArg::Brent => {
            let d = BrentOptions::default();
            Strategy::Brent(BrentOptions {
                range_um: a.range_um.unwrap_or(d.range_um),
                tolerance_um: a.tolerance_um.unwrap_or(d.tolerance_um),
                ..d
            })
        }
        StrategyArg::CoarseFine => Strategy::CoarseFine(CoarseFineOptions::default()),
        StrategyArg::SingleShot => {
            let d = SingleShotOptions::default();
            Strategy::SingleShot(SingleShotOptions {
                tolerance_um: a.tolerance_um.unwrap_or(d.tolerance_um),
                ..d
            })
        }
        StrategyArg::Lock => Strategy::Lock(LockOptions::default()),
    }
}

fn validate(a: &AutofocusArgs) -> anyhow::Result<Config> {
    let live = a
        .rig
        .select(a.sim, "autofocus", " --model FILE", || live::validate(a))?;
    let scene = zfocus::sim::Scene::by_name(&a.scene)
        .map_err(|e| anyhow::anyhow!("--scene {}: {e}", a.scene))?;
    if matches!(scene, zfocus::sim::Scene::Pipette(_)) {
        bail!("--scene pipette: the pipette rides the manipulator; autofocus moves the piezo under a sample (platform-a, platform-b, robot-a, robot-b)");
    }
    let measure: FocusMeasure = a
        .measure
        .parse()
        .map_err(|e| anyhow::anyhow!("--measure: {e}"))?;
    for (flag, v) in [
        ("--range-um", a.range_um),
        ("--step-um", a.step_um),
        ("--tolerance-um", a.tolerance_um),
    ] {
        if let Some(v) = v {
            if !(v.is_finite() && v > 0.0) {
                bail!("{flag} {v} must be a positive number of micrometres");
            }
        }
    }
    if !(a.fps.is_finite() && a.fps > 0.0 && a.fps <= 10_000.0) {
        bail!(
            "--fps {} must be a frame rate in (0, 10000] frames/s",
            a.fps
        );
    }
    if !(a.search_um.is_finite() && (0.0..=100.0).contains(&a.search_um)) {
        bail!("--search-um {} must be in 0..=100 um", a.search_um);
    }
    if !a.focus_at_um.is_finite() {
        bail!("--focus-at-um {} must be a finite position", a.focus_at_um);
    }
    let mode = if a.run.bench {
        if a.start_um.is_some() || a.strategy.is_some() {
            bail!("--bench runs every strategy from seeded starts: drop --start-um and --strategy (or drop --bench for one run)");
        }
        if !(1..=1000).contains(&a.run.runs) {
            bail!("--runs {} must be 1..=1000", a.run.runs);
        }
        if !(a.max_start_um.is_finite() && a.max_start_um > 0.0 && a.max_start_um <= 40.0) {
            bail!("--max-start-um {} must be in (0, 40] um", a.max_start_um);
        }
        Mode::Bench {
            starts_um: seeded_starts(a.run.seed, a.run.runs, a.max_start_um),
            strategies: [
                StrategyArg::SingleShot,
                StrategyArg::Lock,
                StrategyArg::CoarseFine,
                StrategyArg::Brent,
                StrategyArg::Zstack,
            ]
            .map(|s| strategy(a, s))
            .to_vec(),
        }
    } else {
        let Some(s) = a.strategy else {
            bail!("--strategy is missing: zstack, brent, coarse-fine, single-shot or lock (or --bench for all)");
        };
        let start_um = match (a.start_um, &live) {
            (Some(s), _) => s,
            // On --port the run starts where the piezo is.
            (None, Some(_)) => 0.0,
            (None, None) => {
                bail!("--start-um is missing: the defocus to start from, um (e.g. --start-um 2)")
            }
        };
        if !(start_um.is_finite() && start_um.abs() <= 40.0) {
            bail!("--start-um {start_um} must be a defocus within +-40 um");
        }
        // The capture range: the widening search looks --search-um each way and the model
        // sees about 3 um beyond that; from farther, no strategy could see focus.
        let capture = a.search_um + CALIBRATION_HALF_RANGE_UM;
        if start_um.abs() > capture {
            bail!(
                "--start-um {start_um}: outside the capture range +-{capture} um (the widening \
                 search's --search-um {} plus the model's +-{CALIBRATION_HALF_RANGE_UM} um); \
                 start nearer focus or widen --search-um",
                a.search_um
            );
        }
        Mode::One {
            start_um,
            strategy: strategy(a, s),
        }
    };
    Ok(Config {
        scene,
        measure,
        mode,
        model: a.model.clone(),
        focus_at_um: a.focus_at_um,
        fps: a.fps,
        seed: a.run.seed,
        search_um: a.search_um,
        tolerance_um: match a.strategy {
            Some(StrategyArg::SingleShot) => a
                .tolerance_um
                .unwrap_or(SingleShotOptions::default().tolerance_um),
            _ => FocuserConfig::default().tolerance_um,
        },
        json: a.run.json,
        live,
    })
}

/// Runs `zfocus autofocus`; returns the exit code.
pub fn main(args: AutofocusArgs, usage: u8) -> ExitCode {
    run_command(
        args.run.json,
        usage,
        || {
            let mut a = args.clone();
            a.rig.apply_rig_file(a.sim)?;
            validate(&a)
        },
        |c| match &c.live {
            Some(l) => live::execute(c, l),
            None => execute(c).map(|()| true),
        },
    )
}

/// Reads the `--model` file.
fn read_model(p: &std::path::Path) -> anyhow::Result<DepthModel> {
    let text = zfocus::infile::read_text(p)
        .with_context(|| format!("cannot read the model {}", p.display()))?;
    DepthModel::from_json(&text)
        .with_context(|| format!("{} is not a zfocus depth model", p.display()))
}

/// The focuser's settings from the command line.
fn focuser(c: &Config) -> FocuserConfig {
    FocuserConfig {
        axis: Axis::Piezo,
        measure: c.measure,
        tolerance_um: c.tolerance_um,
        search_um: c.search_um,
    }
}

fn execute(c: &Config) -> anyhow::Result<()> {
    use zfocus::sim::{SimConfig, SimSession};

    let sim = SimSession::spawn(SimConfig {
        seed: c.seed,
        ..SimConfig::stepped()
    })
    .context("cannot start the simulated rig")?;
    let rig = sim.rig();
    let mut stage = sim.stage().context("cannot open the rig's port")?;
    let mut camera = RigCamera::new(
        rig,
        c.scene.clone(),
        RigCameraConfig {
            focus_um: c.focus_at_um,
            fps: c.fps,
            seed: c.seed,
        },
    )?;
    // Every strategy gets the model: single-shot and lock estimate with it, and every
    // run is verified by it (no success claimed that the model does not see).
    let estimator = {
        let model = match &c.model {
            Some(p) => {
                let model = read_model(p)?;
                // Before the first move: the model must have been calibrated on this
                // camera's frame size and scene (a 128x128 model once "succeeded" 2 um
                // off on the 256x256 rig).
                check_model(&camera, &model, &p.display().to_string())
                    .with_context(|| format!("--model {}", p.display()))?;
                model
            }
            None => calibrate_sweep(
                &mut stage,
                &mut camera,
                Axis::Piezo,
                &SweepOptions {
                    focus_um: c.focus_at_um,
                    half_range_um: CALIBRATION_HALF_RANGE_UM,
                    step_um: 0.02,
                    scene: Some(c.scene.name().to_owned()),
                },
            )
            .context("calibrating the GPR model on the rig")?,
        };
        Some(DepthEstimator::new(model)?)
    };
    let fc = focuser(c);
    match &c.mode {
        Mode::One { start_um, strategy } => {
            let start = c.focus_at_um + start_um;
            stage
                .move_to(Axis::Piezo, start)
                .with_context(|| format!("placing the object {start_um} um off focus"))?;
            stage.wait_settled(AxisSelect::One(Axis::Piezo), 5.0)?;
            let mut o = run(&mut stage, &mut camera, estimator.as_ref(), fc, strategy)?;
            o.start_defocus_um = Some(*start_um);
            print_outcome(c, c.scene.name(), Some(*start_um), &o);
        }
        Mode::Bench {
            starts_um,
            strategies,
        } => {
            let report = bench(
                &mut stage,
                &mut camera,
                estimator.as_ref(),
                fc,
                c.focus_at_um,
                starts_um,
                strategies,
                |_, _, _| {},
            )?;
            print_bench(c, &report);
        }
    }
    Ok(())
}

/// Prints one run on `on` (the scene, or the live rig), from `start_um` of defocus
/// where it is known.
fn print_outcome(c: &Config, on: &str, start_um: Option<f64>, o: &Outcome) {
    if c.json {
        let v = match start_um {
            Some(s) => json!({"scene": on, "start_um": s, "outcome": o}),
            None => json!({"rig": on, "outcome": o}),
        };
        println!("{v}");
        return;
    }
    println!(
        "{} on {on}{}: {} frames{}, travel {:.3} um, {:.3} s on the rig ({:.2} s here){}",
        o.strategy,
        start_um.map_or_else(String::new, |s| format!(" from {s:+} um")),
        o.frames,
        if o.closing_frame {
            " (+1 closing frame for the score)"
        } else {
            ""
        },
        o.travel_um,
        o.elapsed_s,
        o.wall_s,
        if o.converged {
            ""
        } else {
            "; did not converge"
        }
    );
    if let Some(why) = &o.blind {
        println!("  cannot see focus: {why}; stopped where it was");
    }
    if let Some(d) = o.final_estimate_um {
        println!(
            "  depth model at the end: {d:+.4} um, {}",
            if o.final_in_range == Some(true) {
                "within its calibration"
            } else {
                "outside its calibration (not trusted)"
            }
        );
    }
    println!(
        "  final: piezo {:.4} um, true defocus {}, {} {:.4}",
        o.final_um,
        o.final_defocus_um
            .map_or_else(|| "unknown".to_owned(), |v| format!("{v:+.4} um")),
        o.measure,
        o.final_score
    );
}

fn print_bench(c: &Config, r: &BenchReport) {
    if c.json {
        println!(
            "{}",
            json!({"scene": c.scene.name(), "seed": c.seed, "success_um": SUCCESS_UM, "bench": r})
        );
        return;
    }
    println!(
        "{} runs per strategy on {} from seeded starts (seed {}), |d0| <= {:.2} um; success: |d| <= {SUCCESS_UM} um",
        r.starts_um.len(),
        c.scene.name(),
        c.seed,
        r.starts_um.iter().fold(0.0f64, |m, v| m.max(v.abs())),
    );
    println!(
        "{:<12} {:>8} {:>7} {:>6} {:>17} {:>14} {:>16} {:>16} {:>10} {:>13}",
        "strategy",
        "success",
        "false",
        "blind",
        "capture range um",
        "frames med/max",
        "|error| med um",
        "|error| p90 um",
        "travel um",
        "x single-shot"
    );
    for s in &r.strategies {
        println!(
            "{:<12} {:>7.0}% {:>7} {:>6} {:>17} {:>9}/{:<4} {:>16.4} {:>16.4} {:>10.2} {:>13}",
            s.strategy,
            100.0 * s.success_rate,
            s.false_successes,
            s.blind,
            s.capture_range_um
                .map_or("none".into(), |[lo, hi]| format!("{lo:+.2}..{hi:+.2}")),
            s.frames_median,
            s.frames_max,
            s.error_median_um,
            s.error_p90_um,
            s.travel_mean_um,
            s.frames_vs_single_shot
                .map_or("-".into(), |x| format!("{x:.1}"))
        );
    }
}
