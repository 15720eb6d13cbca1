//! `zfocus servo`: bring the simulated pipette's tip into focus with the manipulator,
//! once or as a benchmark from seeded starts (issue 7), or once on a controller with a
//! live camera (`live`, issue 19). The servo lives in [`zfocus::servo`]; this file
//! parses, validates, sets the rig up and prints.

mod live;

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{bail, Context as _};
use clap::Args;
use serde_json::json;

use zfocus::cnn::{BackendChoice, Classifier, ModelSource};
use zfocus::servo::{ServoBench, ServoOptions, ServoOutcome, SUCCESS_UM};
use zfocus::sim::rig::seeded_starts;
use zfocus::sim::servo::RigServoPlan;

use crate::cli::common::{run_command, BenchArgs};

/// `long_about` of `zfocus servo`.
pub const SERVO_ABOUT: &str = "\
Bring a micropipette's tip into the focal plane with the manipulator's z-axis, on the
simulated rig (paper 2's pipette under a 4x / NA 0.13 objective, 55 um depth of field).

1. coarse: the depth classifier (--model) reads one frame; the manipulator moves by the
   probability-weighted depth, aiming --approach-margin-um above the focal plane so the
   tip always ends its approach from above; again until the class is the central one;
2. fine: the tip is found from the pipette's outline, a --roi-px square around it is
   scored (Laplacian variance) at the present height and 25 and 50 um below, and the
   tip moves to the Gaussian peak of the scores, corrected by --roi-offset-um;
3. verify: one more frame, which must show the tip in the central class.

On a real rig (--port PATH --camera gige[:ID], the `genicam` build): the controller on
the serial port moves the manipulator (homed first) and the live camera sees the
pipette; the servo starts where the manipulator is, --floor-um and --roi-offset-um
must be given (their defaults come from the simulated rig's known focus), and the
tip's true defocus is unknown, so it is reported as unknown (`null` in --json).
Ctrl-C or SIGTERM stops the manipulator and exits 130. A Sutter manipulator controller
instead of a zfocus one: --manipulator mp285:PATH or mpc200:PATH (the servo then runs
in the host; a vendor controller has no zfocus watchdog).

--sim --emulate mp285|mpc200: the simulated rig's manipulator on an emulated Sutter
controller, byte for byte at its baud rate (9600 or 128000), driven by the host's
driver: the same runs, with the time each takes over the slower link.

Safety: the tip is never sent below --floor-um (the dish bottom; default 150 um below
the focal plane): such a move is refused before anything moves and the run stops.
Within --slow-zone-um of the floor the manipulator moves at --slow-speed-um-s. The run
stops, and says why, when the classifier's confidence falls below --min-confidence or
the tip leaves the frame. Only the manipulator moves.

Positions: the manipulator's z grows upwards; the tip is in focus at --focus-at-um
(default 12500 um, where the simulated rig parks the manipulator); a tip defocus of
+110 um means 110 um above the focal plane.

--roi-offset-um: the tip defocus at which the tip region looks sharpest (the region
also holds some of the rising pipette). Default `auto`: measured first on the rig, by
the fine search itself from 5 known heights 4..24 um above focus (15 frames, not
counted in the runs); or a number (the simulated pipette's is about -14.7 um).

--bench runs --runs times from seeded starts uniform in +-120 um and prints the success
rate (|tip defocus| <= 5 um), the frames per run, the final error and the lowest
position reached relative to the floor.

Examples:
  zfocus servo --sim --start-um 110
  zfocus servo --sim --start-um -80 --json
  zfocus servo --sim --bench --runs 20 --seed 3
  zfocus servo --sim --emulate mp285 --bench --runs 20 --seed 3
  zfocus servo --port /dev/ttyACM0 --camera gige --floor-um 12350 --roi-offset-um -14.7
  zfocus servo --manipulator mp285:/dev/ttyUSB0 --camera gige --floor-um 12350 --roi-offset-um -14.7";

/// `zfocus servo`: the command line.
#[derive(Debug, Clone, Args)]
pub struct ServoArgs {
    /// Run on the simulated rig.
    #[arg(long, conflicts_with = "port")]
    pub sim: bool,
    /// With --sim: the manipulator on an emulated Sutter controller instead of the
    /// zfocus one, byte for byte at its baud rate and driven from the host: mp285 (9600
    /// baud) or mpc200 (128000 baud).
    #[arg(long, value_name = "KIND", requires = "sim")]
    pub emulate: Option<String>,
    /// A real rig: --port PATH --camera gige[:ID] and the camera's settings.
    #[command(flatten)]
    pub rig: crate::cli::common::genicam::LiveRigArgs,
    /// With --camera: its frame rate, frames/s (default: the camera's).
    #[arg(long, value_name = "FPS", requires = "camera")]
    pub fps: Option<f64>,
    /// Tip defocus at the start, um (not with --bench).
    #[arg(long, value_name = "UM", allow_negative_numbers = true)]
    pub start_um: Option<f64>,
    /// The depth classifier (ONNX, with its .json card beside it); default: the shipped
    /// models/pipette-depth.onnx, built into the binary.
    #[arg(long, value_name = "FILE")]
    pub model: Option<PathBuf>,
    /// Inference engine.
    #[arg(long, value_enum, default_value = "auto")]
    pub backend: BackendChoice,
    /// Manipulator position at which the tip is in focus, um.
    #[arg(long, value_name = "UM", default_value_t = 12_500.0)]
    pub focus_at_um: f64,
    /// The lowest manipulator position the tip may reach, um (default: focus - 150).
    #[arg(long, value_name = "UM", allow_negative_numbers = true)]
    pub floor_um: Option<f64>,
    /// Coarse moves aim this far above the focal plane, um.
    #[arg(long, value_name = "UM", default_value_t = 12.0)]
    pub approach_margin_um: f64,
    /// Within this distance of the floor the manipulator moves slowly, um.
    #[arg(long, value_name = "UM", default_value_t = 50.0)]
    pub slow_zone_um: f64,
    /// Speed near the floor, um/s.
    #[arg(long, value_name = "UM_PER_S", default_value_t = 50.0)]
    pub slow_speed_um_s: f64,
    /// Speed elsewhere, um/s.
    #[arg(long, value_name = "UM_PER_S", default_value_t = 1000.0)]
    pub speed_um_s: f64,
    /// Stop when the classifier's top probability falls below this.
    #[arg(long, default_value_t = 0.25)]
    pub min_confidence: f64,
    /// Side of the tip-centred region, pixels.
    #[arg(long, default_value_t = 32)]
    pub roi_px: usize,
    /// Tip defocus at which the tip region is sharpest, um, or `auto` (measure it).
    #[arg(
        long,
        value_name = "UM|auto",
        default_value = "auto",
        allow_hyphen_values = true
    )]
    pub roi_offset_um: String,
    /// Seed, benchmark (seeded starts in +-120 um), runs, JSON.
    #[command(flatten)]
    pub run: BenchArgs,
}

/// What to do, validated.
pub struct Config {
    plan: RigServoPlan,
    bench: bool,
    model: ModelSource,
    backend: BackendChoice,
    seed: u64,
    json: bool,
    /// A controller and a live camera instead of the simulated rig.
    live: Option<live::Live>,
}

/// The classifier's trained range, um: starts beyond it are outside what it knows.
const MAX_START_UM: f64 = 120.0;

/// Checks the command line into a [`Config`].
pub fn validate(a: &ServoArgs) -> anyhow::Result<Config> {
    let live = a.rig.select(a.sim, "servo", "", || live::validate(a))?;
    let manipulator = match a.emulate.as_deref() {
        None => None,
        Some(name) => match zfocus::sim::DeviceKind::from_name(name) {
            Some(zfocus::sim::DeviceKind::PiE709) => bail!(
                "--emulate pi-e709: the PI E-709 drives the piezo; the servo moves the manipulator: mp285 or mpc200"
            ),
            Some(kind) => Some(kind),
            None => bail!("--emulate {name}: unknown device; expected mp285 or mpc200"),
        },
    };
    if !(a.focus_at_um.is_finite() && (200.0..=24_800.0).contains(&a.focus_at_um)) {
        bail!(
            "--focus-at-um {} must lie in 200..=24800 um (the manipulator's 25 mm travel, with room for the floor and the starts)",
            a.focus_at_um
        );
    }
    let floor_um = a.floor_um.unwrap_or(a.focus_at_um - 150.0);
    let mut options = ServoOptions::with_floor(floor_um);
    options.approach_margin_um = a.approach_margin_um;
    options.slow_zone_um = a.slow_zone_um;
    options.slow_speed_um_per_s = a.slow_speed_um_s;
    options.speed_um_per_s = a.speed_um_s;
    options.min_confidence = a.min_confidence;
    options.roi_px = a.roi_px;
    let roi_offset_um = match a.roi_offset_um.as_str() {
        "auto" => None,
        v => {
            let x: f64 = v
                .parse()
                .map_err(|_| anyhow::anyhow!("--roi-offset-um {v}: a number of um or `auto`"))?;
            if !(x.is_finite() && x.abs() <= 50.0) {
                bail!("--roi-offset-um {x} must be within +-50 um");
            }
            options.roi_peak_offset_um = x;
            Some(x)
        }
    };
    // The library checks the rest of the options; check them here too, so that a bad
    // value is a usage error before the rig starts.
    options.validate().map_err(|e| anyhow::anyhow!("{e}"))?;
    let starts_um = if live.is_some() {
        Vec::new()
    } else if a.run.bench {
        if a.start_um.is_some() {
            bail!("--bench runs from seeded starts: drop --start-um (or drop --bench for one run)");
        }
        if !(1..=1000).contains(&a.run.runs) {
            bail!("--runs {} must be 1..=1000", a.run.runs);
        }
        seeded_starts(a.run.seed, a.run.runs, MAX_START_UM)
    } else {
        let Some(s) = a.start_um else {
            bail!("--start-um is missing: the tip's defocus to start from, um (e.g. --start-um 110), or --bench");
        };
        if !(s.is_finite() && s.abs() <= MAX_START_UM) {
            bail!("--start-um {s} must be within +-{MAX_START_UM} um (the classifier's range)");
        }
        vec![s]
    };
    if let Some(lowest) = starts_um.iter().map(|s| a.focus_at_um + s).reduce(f64::min) {
        if lowest < floor_um {
            bail!(
                "a start at {lowest:.1} um lies below the floor at {floor_um:.1} um: raise --floor-um's margin or start higher"
            );
        }
    }
    let model = crate::cli::common::pipette_model(a.model.clone(), "--model")?;
    Ok(Config {
        plan: RigServoPlan {
            starts_um,
            focus_at_um: a.focus_at_um,
            roi_offset_um,
            options,
            seed: a.run.seed,
            manipulator,
        },
        bench: a.run.bench,
        model,
        backend: a.backend,
        seed: a.run.seed,
        json: a.run.json,
        live,
    })
}

/// Runs `zfocus servo`; returns the exit code (1 when the run stopped short of focus).
pub fn main(args: ServoArgs, usage: u8) -> ExitCode {
    run_command(
        args.run.json,
        usage,
        || {
            let mut a = args.clone();
            if a.rig.piezo.is_some() {
                bail!("the servo moves only the manipulator: drop --piezo (it would not be used)");
            }
            a.rig.apply_rig_file(a.sim)?;
            // A rig file names the whole rig; its piezo controller is left alone.
            a.rig.piezo = None;
            validate(&a)
        },
        |c| match &c.live {
            Some(l) => live::execute(c, l),
            None => execute(c),
        },
    )
}

/// The result of [`run`].
pub struct RigServo {
    /// The backend's description.
    pub backend: String,
    /// The region offset used, um.
    pub roi_offset_um: f64,
    /// Whether [`Self::roi_offset_um`] was measured by a sweep.
    pub roi_offset_measured: bool,
    /// One run, or the benchmark.
    pub bench: ServoBench,
}

/// Loads the classifier and runs the servo from each start on the simulated rig
/// ([`zfocus::sim::servo::run_on_rig`]).
fn run(c: &Config) -> anyhow::Result<RigServo> {
    let mut classifier = Classifier::load_from(&c.model, c.backend)
        .with_context(|| format!("cannot load the depth classifier {}", c.model))?;
    let r = zfocus::sim::servo::run_on_rig(&c.plan, &mut classifier, |i, o| {
        if c.bench && !c.json {
            eprintln!(
                "run {:>3}: {:+7.1} um -> {} in {} frames",
                i + 1,
                c.plan.starts_um[i],
                opt_um(o.final_defocus_um),
                o.frames
            );
        }
    })
    .map_err(|e| {
        // Name the model where the fault is the model's, not the rig's.
        use zfocus::servo::ServoError;
        use zfocus::sim::servo::RigServoError;
        let the_model = matches!(
            &e,
            RigServoError::Servo(
                ServoError::Cnn(_) | ServoError::Misfit(_) | ServoError::NoDepthHead(_)
            )
        );
        let e = anyhow::Error::from(e);
        if the_model {
            e.context(format!("the depth classifier {}", c.model))
        } else {
            e
        }
    })?;
    Ok(RigServo {
        backend: classifier.backend().describe(),
        roi_offset_um: r.roi_offset_um,
        roi_offset_measured: r.roi_offset_measured,
        bench: r.bench,
    })
}

fn execute(c: &Config) -> anyhow::Result<bool> {
    let r = run(c)?;
    if c.bench {
        print_bench(c, &r);
        Ok(true)
    } else {
        let o = &r.bench.outcomes[0];
        let rig = sim_rig_name(&c.plan);
        print_outcome(
            c,
            &rig,
            &r.backend,
            r.roi_offset_um,
            r.roi_offset_measured,
            o,
        );
        Ok(o.converged)
    }
}

fn opt_um(v: Option<f64>) -> String {
    v.map_or("-".into(), |v| format!("{v:+.2} um"))
}

/// The simulated rig `plan` runs on, as the reports name it.
fn sim_rig_name(plan: &RigServoPlan) -> String {
    match plan.manipulator {
        None => "the simulated rig (zfocus controller)".to_owned(),
        Some(kind) => format!(
            "the simulated rig with an emulated {} ({} baud; the loop runs in the host)",
            kind.name(),
            zfocus::sim::vendor_kind(kind).baud()
        ),
    }
}

/// Prints one run on `rig` (the classifier's `backend`, the region offset used and
/// whether it was measured).
fn print_outcome(
    c: &Config,
    rig: &str,
    backend: &str,
    roi_offset_um: f64,
    roi_offset_measured: bool,
    o: &ServoOutcome,
) {
    if c.json {
        println!(
            "{}",
            json!({"rig": rig, "backend": backend, "roi_offset_um": roi_offset_um,
                   "roi_offset_measured": roi_offset_measured, "outcome": o})
        );
        return;
    }
    println!("rig: {rig}");
    println!("classifier: {} on {backend}", c.model);
    println!(
        "{:>5} {:<7} {:>11} {:>10} {:>8} {:>6} {:>12} {:>12}",
        "frame", "phase", "z um", "class um", "mean um", "conf", "roi score", "true d um"
    );
    for s in &o.trace {
        println!(
            "{:>5} {:<7} {:>11.2} {:>10} {:>8} {:>6} {:>12} {:>12}",
            s.frame,
            s.phase,
            s.z_um,
            s.class
                .map_or("-".into(), |k| format!("{:+.0}", k.centre_um)),
            s.class.map_or("-".into(), |k| format!("{:+.1}", k.mean_um)),
            s.class
                .map_or("-".into(), |k| format!("{:.2}", k.confidence)),
            s.roi_score.map_or("-".into(), |v| format!("{v:.1}")),
            s.true_defocus_um.map_or("-".into(), |v| format!("{v:+.2}")),
        );
    }
    println!(
        "{} in {} frames ({} coarse moves), travel {:.1} um, {:.2} s on the rig ({:.2} s here)",
        match &o.stopped {
            None => "in focus".to_owned(),
            Some(s) => format!("stopped: {s}"),
        },
        o.frames,
        o.coarse_moves,
        o.travel_um,
        o.elapsed_s,
        o.wall_s
    );
    let unknown =
        |v: Option<f64>| v.map_or_else(|| "unknown".to_owned(), |v| format!("{v:+.2} um"));
    println!(
        "  tip defocus {} -> {}; lowest position {:.2} um, floor {:.2} um",
        unknown(o.start_defocus_um),
        unknown(o.final_defocus_um),
        o.lowest_um,
        o.floor_um
    );
}

fn print_bench(c: &Config, r: &RigServo) {
    let b = &r.bench;
    if c.json {
        println!(
            "{}",
            json!({"seed": c.seed, "success_um": SUCCESS_UM, "rig": sim_rig_name(&c.plan),
                   "backend": r.backend, "roi_offset_um": r.roi_offset_um, "bench": b})
        );
        return;
    }
    println!(
        "{} servo runs from seeded starts in +-{MAX_START_UM} um (seed {}) on {}, {}; success: |tip defocus| <= {SUCCESS_UM} um",
        b.runs,
        c.seed,
        sim_rig_name(&c.plan),
        r.backend
    );
    println!(
        "success {:.0}% ({} of {}), {} within 5 frames; frames median {} max {}",
        100.0 * b.success_rate,
        b.successes,
        b.runs,
        b.within_5_frames,
        b.frames_median,
        b.frames_max
    );
    println!(
        "final |defocus|: median {:.2} um, p90 {:.2} um, max {:.2} um; lowest position {:.1} um above the floor",
        b.error_median_um, b.error_p90_um, b.error_max_um, b.lowest_above_floor_um
    );
    println!(
        "time per run on the rig's clock: median {:.2} s, max {:.2} s",
        b.time_median_s, b.time_max_s
    );
    for s in &b.stops {
        println!("  stopped: {s}");
    }
}
