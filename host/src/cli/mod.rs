//! The `zfocus` command line: one module per command (its syntax, its validation, a
//! call of the library, its printing), [`common`] for what they share, and the
//! top-level syntax and dispatch here. No command module imports another.
//!
//! Exit codes: 0 success, 1 the command failed, 2 the command line was wrong.

use std::ffi::OsString;
use std::process::ExitCode;

pub mod analyze;
#[cfg(feature = "sim")]
pub mod autofocus;
pub mod calibrate;
pub mod camera;
pub mod classify;
pub mod common;
#[cfg(feature = "sim")]
pub mod demo;
#[cfg(feature = "sim")]
pub mod fuse;
pub mod measure;
#[cfg(feature = "sim")]
pub mod serve;
#[cfg(feature = "sim")]
pub mod servo;
#[cfg(feature = "sim")]
pub mod sim;
pub mod stage;
#[cfg(feature = "sim")]
pub mod track;

use clap::{Parser, Subcommand};
use common::print_error;

const ABOUT: &str = "Keep a microscopic object in focus and drive the z-stage of a zfocus rig.";

const LONG_ABOUT: &str = "\
Keep a microscopic object in focus and drive the z-stage of a zfocus rig.

Positions are micrometres (um), speeds um/s, times seconds; the soft limits are the
controller's (`zfocus stage info`). Every command that talks to a rig takes --port PATH
(a serial port), or runs the simulated rig inside the process (--sim, the default
without --port): the real controller firmware on simulated hardware, over a real
pseudo-terminal. See `zfocus stage --help`.

`zfocus sim` renders frames with the simulated microscope camera (through-focus stacks,
videos, labelled data sets, contact sheets); see `zfocus sim --help`.";

/// `zfocus`: the command line.
#[derive(Debug, Parser)]
#[command(name = "zfocus", version, about = ABOUT, long_about = LONG_ABOUT)]
pub struct Cli {
    /// What to do.
    #[command(subcommand)]
    pub command: TopCommand,
}

/// Top-level commands.
#[derive(Debug, Subcommand)]
pub enum TopCommand {
    /// Drive the z-stage: piezo and manipulator (positions in um; --sim or --port PATH).
    #[command(long_about = stage::STAGE_ABOUT)]
    Stage(stage::StageArgs),
    /// Print every focus measure of every frame of image files (TIFF stacks, PNG/TIFF folders).
    #[command(long_about = measure::MEASURE_ABOUT)]
    Measure(measure::MeasureArgs),
    /// Calibrate a GPR depth-from-focus model from a z-stack or a simulated piezo sweep.
    #[command(long_about = calibrate::CALIBRATE_ABOUT)]
    Calibrate(calibrate::CalibrateArgs),
    /// Live GenICam cameras (GigE Vision, USB3 Vision): list, describe, grab frames.
    #[command(long_about = camera::CAMERA_ABOUT)]
    Camera(camera::CameraArgs),
    /// Estimate depth in every frame of a stack or video with a calibrated model.
    #[command(long_about = analyze::ANALYZE_ABOUT)]
    Analyze(analyze::AnalyzeArgs),
    /// Classify frames with a CNN (ONNX, via ort on tract or ONNX Runtime): depth class, pose.
    #[command(long_about = classify::CLASSIFY_ABOUT)]
    Classify(classify::ClassifyArgs),
    /// Run the controller's depth filter over recorded per-frame measurements (CSV).
    #[cfg(feature = "sim")]
    #[command(long_about = fuse::FUSE_ABOUT)]
    Fuse(fuse::FuseArgs),
    /// Track a moving object's depth on the simulated rig, optionally with the focus lock.
    #[cfg(feature = "sim")]
    #[command(long_about = track::TRACK_ABOUT)]
    Track(track::TrackArgs),
    /// Render frames with the simulated camera: stacks, videos, data sets, frames, contact sheets (um, s).
    #[cfg(feature = "sim")]
    #[command(long_about = sim::args::SIM_ABOUT)]
    Sim(sim::args::SimArgs),
    /// Bring an object into focus with the piezo (zstack, brent, coarse-fine, single-shot, lock), or benchmark them.
    #[cfg(feature = "sim")]
    #[command(long_about = autofocus::AUTOFOCUS_ABOUT)]
    Autofocus(autofocus::AutofocusArgs),
    /// Bring a micropipette's tip into focus with the manipulator (classifier, then a fine search), or benchmark it.
    #[cfg(feature = "sim")]
    #[command(long_about = servo::SERVO_ABOUT)]
    Servo(servo::ServoArgs),
    /// Run the rig as a service: an HTTP + WebSocket API on loopback and a live view in the browser.
    #[cfg(feature = "sim")]
    #[command(long_about = serve::SERVE_ABOUT)]
    Serve(serve::ServeArgs),
    /// The whole story on the simulated rig: calibrate, autofocus vs brent and zstack, focus lock on a drift, pipette servo; a report folder.
    #[cfg(feature = "sim")]
    #[command(long_about = demo::DEMO_ABOUT)]
    Demo(demo::DemoArgs),
}

/// Exit code of a command line that does not parse or validate.
const USAGE: u8 = 2;

/// Runs the command line in `argv` (program name first).
pub fn main(argv: Vec<OsString>) -> ExitCode {
    // Known before parsing, so that even a parse error is one JSON object.
    let json = argv.iter().skip(1).any(|a| a == "--json");
    // Ctrl-C and SIGTERM: temporary outputs removed, motion stopped (see zfocus::interrupt).
    if let Err(e) = zfocus::interrupt::install() {
        print_error(&format!("cannot install the signal handlers: {e}"), json);
        return ExitCode::FAILURE;
    }
    let cli = match Cli::try_parse_from(&argv) {
        Ok(cli) => cli,
        Err(e) => return parse_error(e, json),
    };
    match cli.command {
        TopCommand::Stage(args) => stage::main(args, USAGE),
        TopCommand::Measure(args) => measure::main(args, USAGE),
        TopCommand::Calibrate(args) => calibrate::main_calibrate(args, USAGE),
        TopCommand::Camera(args) => camera::main(args, USAGE),
        TopCommand::Analyze(args) => analyze::main_analyze(args, USAGE),
        TopCommand::Classify(args) => classify::main_classify(args, USAGE),
        #[cfg(feature = "sim")]
        TopCommand::Fuse(args) => fuse::main_fuse(args, USAGE),
        #[cfg(feature = "sim")]
        TopCommand::Track(args) => track::main_track(args, USAGE),
        #[cfg(feature = "sim")]
        TopCommand::Sim(args) => sim::main(args, USAGE),
        #[cfg(feature = "sim")]
        TopCommand::Autofocus(args) => autofocus::main(args, USAGE),
        #[cfg(feature = "sim")]
        TopCommand::Servo(args) => servo::main(args, USAGE),
        #[cfg(feature = "sim")]
        TopCommand::Serve(args) => serve::main(args, USAGE),
        #[cfg(feature = "sim")]
        TopCommand::Demo(args) => demo::main(args, USAGE),
    }
}

fn parse_error(e: clap::Error, json: bool) -> ExitCode {
    use clap::error::ErrorKind;
    let is_request = matches!(e.kind(), ErrorKind::DisplayHelp | ErrorKind::DisplayVersion);
    if json && !is_request {
        let rendered = e.render().to_string();
        let message = rendered.trim().trim_start_matches("error: ");
        print_error(message, true);
        return ExitCode::from(USAGE);
    }
    // Help and version go to stdout with code 0; errors to stderr with code 2.
    let _ = e.print();
    if e.use_stderr() {
        ExitCode::from(USAGE)
    } else {
        ExitCode::SUCCESS
    }
}
