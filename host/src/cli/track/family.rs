//! `zfocus track --family`: the tracking benchmark (issue 16). Every trajectory of a fixed
//! family runs through the whole loop on the simulated rig (one platform calibration shared
//! by all), and one row per trajectory reports raw and fused RMSE, fused / raw, settled /
//! raw (`zfocus::replay::settle`), the gate's rejections, the longest run of consecutive
//! rejections and the filter's re-acquisitions;
//! with `--lock`, the lock's rows report the residual defocus RMS and the lock losses.
//!
//! It lives in the command line rather than in `host/benches/` because the loop it runs is
//! `track`'s own (`track_once`: calibration, estimator, sigma scale, rig set-up), and a
//! bench binary sees only the library. It is a benchmark: it prints figures and asserts
//! nothing (the tests of issue 16 assert behaviour).

use anyhow::Context as _;
use serde::Serialize;
use serde_json::json;

use super::{platform_model, track_once, TrackArgs, TrackSummary};
use crate::cli::common::TrajectoryArg;

/// One trajectory of the family.
#[derive(Debug, Clone, Copy)]
struct Member {
    /// The motion.
    trajectory: TrajectoryArg,
    /// Amplitude (sine, triangle; random walk: its bounds), um.
    amplitude_um: f64,
    /// Period (sine, triangle, steps), s.
    period_s: f64,
    /// Random walk: RMS step per frame, um.
    rms_step_um: f64,
    /// Steps: their height, um.
    steps_um: Option<f64>,
}

const fn periodic(trajectory: TrajectoryArg, amplitude_um: f64, period_s: f64) -> Member {
    Member {
        trajectory,
        amplitude_um,
        period_s,
        rms_step_um: 0.0,
        steps_um: None,
    }
}

const fn walk(rms_step_um: f64) -> Member {
    Member {
        trajectory: TrajectoryArg::RandomWalk,
        amplitude_um: 2.5,
        period_s: 1.0,
        rms_step_um,
        steps_um: None,
    }
}

const fn steps(step_um: f64, period_s: f64) -> Member {
    Member {
        trajectory: TrajectoryArg::Static,
        amplitude_um: step_um,
        period_s,
        rms_step_um: 0.0,
        steps_um: Some(step_um),
    }
}

/// Without the lock: the object stays within the +-3 um calibration.
const TRACKING: [Member; 13] = [
    periodic(TrajectoryArg::Sine, 2.0, 5.0),
    periodic(TrajectoryArg::Sine, 2.0, 3.0),
    periodic(TrajectoryArg::Sine, 1.0, 2.0),
    periodic(TrajectoryArg::Sine, 2.5, 10.0),
    periodic(TrajectoryArg::Triangle, 2.0, 5.0),
    periodic(TrajectoryArg::Triangle, 2.5, 5.0),
    periodic(TrajectoryArg::Triangle, 2.0, 3.0),
    periodic(TrajectoryArg::Triangle, 2.5, 3.0),
    periodic(TrajectoryArg::Triangle, 1.0, 2.0),
    walk(0.02),
    walk(0.05),
    steps(0.5, 2.0),
    steps(-0.5, 2.0),
];

/// With the lock: the lock rows and their neighbours.
const LOCKED: [Member; 5] = [
    periodic(TrajectoryArg::Triangle, 4.0, 5.0),
    periodic(TrajectoryArg::Triangle, 4.0, 3.0),
    periodic(TrajectoryArg::Triangle, 2.5, 3.0),
    periodic(TrajectoryArg::Sine, 4.0, 3.0),
    steps(0.5, 2.0),
];

/// One row of the table.
#[derive(Debug, Clone, Serialize)]
struct Row {
    /// e.g. `triangle 2.5 um / 5 s`.
    name: String,
    /// The run's figures.
    summary: TrackSummary,
}

fn name(m: &Member) -> String {
    match (m.trajectory, m.steps_um) {
        (_, Some(s)) => format!("steps {s:+} um / {} s", m.period_s),
        (TrajectoryArg::RandomWalk, None) => format!("random walk {} um/frame", m.rms_step_um),
        (TrajectoryArg::Sine, None) => format!("sine {} um / {} s", m.amplitude_um, m.period_s),
        (TrajectoryArg::Triangle, None) => {
            format!("triangle {} um / {} s", m.amplitude_um, m.period_s)
        }
        (TrajectoryArg::Static, None) => "static".into(),
        (TrajectoryArg::Ramp, None) => format!("ramp {} um", m.amplitude_um),
    }
}

/// The trace file of `m` in the family's `--out DIR`: the row's name as a file name
/// (`sine-2um-5s.csv`, `steps-down-0.5um-2s.csv`).
fn file_name(m: &Member) -> String {
    let stem = match (m.trajectory, m.steps_um) {
        (_, Some(s)) => format!(
            "steps-{}-{}um-{}s",
            if s < 0.0 { "down" } else { "up" },
            s.abs(),
            m.period_s
        ),
        (TrajectoryArg::RandomWalk, None) => format!("random-walk-{}um", m.rms_step_um),
        (TrajectoryArg::Sine, None) => format!("sine-{}um-{}s", m.amplitude_um, m.period_s),
        (TrajectoryArg::Triangle, None) => {
            format!("triangle-{}um-{}s", m.amplitude_um, m.period_s)
        }
        (TrajectoryArg::Static, None) => "static".into(),
        (TrajectoryArg::Ramp, None) => format!("ramp-{}um", m.amplitude_um),
    };
    format!("{stem}.csv")
}

fn members(lock: bool) -> &'static [Member] {
    if lock {
        &LOCKED
    } else {
        &TRACKING
    }
}

/// The trace files `--family --out DIR` writes (`lock`: the lock's rows), checked before
/// the first run.
pub(super) fn file_names(lock: bool) -> Vec<String> {
    members(lock).iter().map(file_name).collect()
}

/// Runs the family (`a.lock`: the lock's rows) and prints the table or one JSON object.
pub(super) fn run(a: &TrackArgs) -> anyhow::Result<()> {
    if a.scene.starts_with("robot") {
        anyhow::bail!("--family runs on the platforms (platform-a, platform-b); the robots' estimators are compared by --compare");
    }
    if !a.json {
        eprintln!("calibrating {} once for the whole family", a.scene);
    }
    if let Some(dir) = &a.out {
        std::fs::create_dir_all(dir)
            .with_context(|| format!("cannot make the trace folder {}", dir.display()))?;
    }
    let model = platform_model(a)?;
    let mut rows = Vec::new();
    let mut written = Vec::new();
    for m in members(a.lock) {
        let run = TrackArgs {
            trajectory: m.trajectory,
            amplitude_um: m.amplitude_um,
            period_s: m.period_s,
            rms_step_um: m.rms_step_um,
            steps_um: m.steps_um,
            // Steps start from the focal plane; the rest are centred there.
            start_um: 0.0,
            family: false,
            out: a.out.as_ref().map(|d| d.join(file_name(m))),
            report: None,
            ..a.clone()
        };
        let summary = track_once(&run, Some(&model), true)?;
        written.extend(run.out.map(|p| p.display().to_string()));
        let row = Row {
            name: name(m),
            summary,
        };
        if !a.json {
            print_row(&row, a.lock);
        }
        rows.push(row);
    }
    if a.json {
        println!(
            "{}",
            json!({"scene": a.scene, "lock": a.lock, "duration_s": a.duration_s, "fps": a.fps,
                   "seed": a.seed, "rows": rows, "written": written})
        );
    } else {
        let ratios: Vec<f64> = rows
            .iter()
            .filter_map(|r| r.summary.fused_over_raw)
            .collect();
        let best = ratios.iter().copied().fold(f64::INFINITY, f64::min);
        let worst = ratios.iter().copied().fold(0.0, f64::max);
        println!("fused / raw: best {best:.2}, worst {worst:.2}");
        let settled: Vec<f64> = rows
            .iter()
            .filter_map(|r| r.summary.settled_over_raw)
            .collect();
        println!(
            "settled / raw (a frame late: rejections the next estimate confirmed as motion settle at their measurement): worst {:.2}",
            settled.iter().copied().fold(0.0, f64::max)
        );
        for w in &written {
            println!("wrote {w}");
        }
    }
    Ok(())
}

fn print_row(r: &Row, lock: bool) {
    let s = &r.summary;
    let mut line = format!(
        "{:<28} raw {:.4} um  fused {}  fused/raw {}  settled/raw {}  rejected {:>4}  longest run {:>3}  re-acquired {:>3}",
        r.name,
        s.raw_rmse_um,
        s.fused_rmse_um.map_or("-".into(), |f| format!("{f:.4} um")),
        s.fused_over_raw.map_or("-".into(), |f| format!("{f:.2}")),
        s.settled_over_raw.map_or("-".into(), |f| format!("{f:.2}")),
        s.outliers,
        s.longest_rejection_run,
        s.reacquisitions
    );
    if lock {
        line += &format!(
            "  residual {}  losses {}{}",
            s.lock_rms_residual_um
                .map_or("-".into(), |v| format!("{v:.4} um")),
            s.lock_losses.unwrap_or(0),
            if s.lost_reasons.is_empty() {
                String::new()
            } else {
                format!(" ({})", s.lost_reasons.join(", "))
            }
        );
    }
    println!("{line}");
}
