//! `zfocus fuse`: the controller's own Kalman filter (the firmware's, run in-process by
//! [`zfocus::replay`]) over recorded per-frame measurements from a CSV.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::Args;
use serde_json::json;

use zfocus::outfile::Outputs;
use zfocus::replay::{fuse, read_measurements_with, FuseSummary, Fused};

use crate::cli::common::trace::{
    opt, trace_plots, tuning, FilterModelArgs, TraceRow, TRACE_REPORT,
};
use crate::cli::common::{
    json_path, note_non_utf8, print_error, report_files, write_file, ReportArgs,
};

/// `long_about` of `zfocus fuse`.
pub const FUSE_ABOUT: &str = "\
Run the controller's depth filter (the firmware's own code) over a recorded CSV of
per-frame measurements, to tune it offline. --filter imm (the default, as `track`
without --lock): three motion models (constant acceleration, constant velocity, random
walk) mixed frame by frame by how well each predicts; --filter cv (the default with
--process-noise): paper 1's Kalman filter, eqs. 10-11, state [defocus, rate],
white-acceleration process noise. Both gate outliers (Mahalanobis) and re-acquire
after two agreeing rejections.

Input columns (a header, one row per frame, in time order; others are ignored):
  time_s     exposure time of the frame, s
  depth_um   the measured defocus, um (e.g. `zfocus analyze --out`'s depth_um)
  sigma_um   its standard deviation, um (> 0); or the column --sigma-column names,
             e.g. analyze's measurement_sigma_um (the sigma `track` sends)
  stage_um   optional: stage position at exposure, um (a known input to the filter)
  truth_um   optional: the true defocus, for the RMSE figures
  frame      optional: the frame index

Output (--out): frame,time_s,raw_um,fused_um,fused_sigma_um,rate_um_per_s,status,truth_um,
settled_um (status: fused, or why the measurement was rejected: outlier, not_finite, ...).
fused_um is what the controller knew on the frame; settled_um is the estimate once the
gate's verdict on the frame is settled: a rejection that the filter's estimate on the
next frame it accepts confirmed as motion (a step, not an outlier) settles at its
measurement.

Example:
  zfocus analyze --model model.json video.tif --truth video.csv --out depth.csv
  zfocus fuse --input depth.csv --out fused.csv --json
  zfocus fuse --input depth.csv --sigma-column measurement_sigma_um --out fused-m.csv
  zfocus fuse --input depth.csv --filter cv --process-noise 1e6 --out fused-cv.csv";

/// `zfocus fuse`: the command line.
#[derive(Debug, Clone, Args)]
pub struct FuseArgs {
    /// The measurements CSV.
    #[arg(long, value_name = "CSV")]
    pub input: PathBuf,
    /// Process noise q of the cv filter's white-acceleration model, nm^2/s^3 (implies
    /// --filter cv unless --filter imm, which refuses it).
    #[arg(long, value_name = "Q")]
    pub process_noise: Option<f32>,
    /// Outlier gate, standard deviations of the innovation.
    #[arg(long, value_name = "SIGMAS")]
    pub gate_sigma: Option<f32>,
    /// The filter model.
    #[command(flatten)]
    pub filter_model: FilterModelArgs,
    /// The column of each frame's sigma, um (e.g. `measurement_sigma_um` of `analyze
    /// --out`: the sigma `track` sends).
    #[arg(long, value_name = "NAME", default_value = "sigma_um")]
    pub sigma_column: String,
    /// The fused CSV to write; refused if it exists, unless --force.
    #[arg(long, value_name = "CSV")]
    pub out: PathBuf,
    /// Plots, --force, JSON.
    #[command(flatten)]
    pub output: ReportArgs,
}

/// Runs `zfocus fuse`; returns the exit code.
pub fn main_fuse(args: FuseArgs, usage: u8) -> ExitCode {
    let t = match tuning(
        args.process_noise,
        args.gate_sigma,
        &args.filter_model,
        false,
    ) {
        Ok(t) => t,
        Err(e) => {
            print_error(&format!("{e:#}"), args.output.json);
            return ExitCode::from(usage);
        }
    };
    let checked = (|| -> anyhow::Result<()> {
        let mut outputs = Outputs::new(args.output.force).input(&args.input);
        outputs.check_file(&args.out)?;
        if let Some(dir) = &args.output.report {
            outputs.check_files_in(
                dir,
                report_files(&TRACE_REPORT[..2]).iter().map(String::as_str),
            )?;
        }
        Ok(())
    })();
    if let Err(e) = checked {
        print_error(&format!("{e:#}"), args.output.json);
        return ExitCode::from(usage);
    }
    match run_fuse(&args, t) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            print_error(&format!("{e:#}"), args.output.json);
            ExitCode::FAILURE
        }
    }
}

fn run_fuse(a: &FuseArgs, t: zfocus_protocol::FilterTuning) -> anyhow::Result<()> {
    let rows = read_measurements_with(&a.input, &a.sigma_column)?;
    let (fused, summary) = fuse(&rows, t);
    write_fused(&a.out, &fused)?;
    let mut written = vec![a.out.display().to_string()];
    if let Some(dir) = &a.output.report {
        let trace: Vec<TraceRow> = fused.iter().map(TraceRow::from_fused).collect();
        for p in trace_plots(dir, &trace)? {
            written.push(p.display().to_string());
        }
    }
    if a.output.json {
        let mut v = json!({"input": json_path(&a.input), "tuning": t, "summary": summary, "written": written});
        note_non_utf8(&mut v, &[&a.input, &a.out]);
        println!("{v}");
    } else {
        print_summary(&summary);
        for w in &written {
            println!("wrote {w}");
        }
    }
    Ok(())
}

fn print_summary(s: &FuseSummary) {
    println!(
        "fused {} frames: {} accepted, {} outliers, {} invalid, {} re-acquisitions, longest run of rejections {}",
        s.frames, s.accepted, s.outliers, s.invalid, s.reacquisitions, s.longest_rejection_run
    );
    if let (Some(r), Some(f)) = (s.raw_rmse_um, s.fused_rmse_um) {
        println!(
            "  RMSE against truth: raw {r:.4} um, fused {f:.4} um ({:.2} x raw)",
            f / r
        );
        if let Some(st) = s.settled_rmse_um {
            println!(
                "  settled (rejections the next estimate reversed: {}): {st:.4} um ({:.2} x raw)",
                s.reversed,
                st / r
            );
        }
    }
}

fn write_fused(path: &Path, rows: &[Fused]) -> anyhow::Result<()> {
    use std::fmt::Write as _;
    let mut s = String::from(
        "frame,time_s,raw_um,fused_um,fused_sigma_um,rate_um_per_s,status,truth_um,settled_um\n",
    );
    for r in rows {
        let _ = writeln!(
            s,
            "{},{},{},{},{},{},{},{},{}",
            r.frame,
            r.time_s,
            r.raw_um,
            opt(r.fused_um),
            opt(r.fused_sigma_um),
            opt(r.rate_um_per_s),
            r.status,
            opt(r.truth_um),
            opt(r.settled_um)
        );
    }
    write_file(path, &s)
}
