//! The `zfocus` command line: parse ([`args`]), validate into a config
//! ([`config`]), run ([`run`]), print ([`output`]).
//!
//! Exit codes: 0 success, 1 the command failed, 2 the command line was wrong.

use std::ffi::OsString;
use std::process::ExitCode;

use clap::Parser as _;

pub mod args;
#[cfg(feature = "sim")]
pub mod autofocus;
pub mod calibrate;
pub mod classify;
pub mod config;
pub mod connect;
#[cfg(feature = "sim")]
pub mod demo;
pub mod measure;
pub mod output;
pub mod run;
#[cfg(feature = "sim")]
pub mod servo;
#[cfg(feature = "sim")]
pub mod sim;
#[cfg(feature = "sim")]
pub mod track;

use args::{Cli, TopCommand};

/// Exit code of a command line that does not parse or validate.
const USAGE: u8 = 2;

/// Runs the command line in `argv` (program name first).
pub fn main(argv: Vec<OsString>) -> ExitCode {
    // Known before parsing, so that even a parse error is one JSON object.
    let json = argv.iter().skip(1).any(|a| a == "--json");
    // Ctrl-C and SIGTERM: temporary outputs removed, motion stopped (see zfocus::interrupt).
    if let Err(e) = zfocus::interrupt::install() {
        output::print_error(&format!("cannot install the signal handlers: {e}"), json);
        return ExitCode::FAILURE;
    }
    let cli = match Cli::try_parse_from(&argv) {
        Ok(cli) => cli,
        Err(e) => return parse_error(e, json),
    };
    match cli.command {
        TopCommand::Stage(args) => stage(args),
        TopCommand::Measure(args) => measure::main(args, USAGE),
        TopCommand::Calibrate(args) => calibrate::main_calibrate(args, USAGE),
        TopCommand::Analyze(args) => calibrate::main_analyze(args, USAGE),
        TopCommand::Classify(args) => classify::main_classify(args, USAGE),
        #[cfg(feature = "sim")]
        TopCommand::Fuse(args) => track::main_fuse(args, USAGE),
        #[cfg(feature = "sim")]
        TopCommand::Track(args) => track::main_track(args, USAGE),
        #[cfg(feature = "sim")]
        TopCommand::Sim(args) => sim::main(args, USAGE),
        #[cfg(feature = "sim")]
        TopCommand::Autofocus(args) => autofocus::main(args, USAGE),
        #[cfg(feature = "sim")]
        TopCommand::Servo(args) => servo::main(args, USAGE),
        #[cfg(feature = "sim")]
        TopCommand::Demo(args) => demo::main(args, USAGE),
    }
}

fn stage(args: args::StageArgs) -> ExitCode {
    let json = args.json;
    let config = match config::validate(args) {
        Ok(c) => c,
        Err(e) => {
            output::print_error(&e.to_string(), json);
            return ExitCode::from(USAGE);
        }
    };
    match run::run(&config) {
        Ok(report) => {
            output::print_report(&report, config.json);
            ExitCode::SUCCESS
        }
        Err(e) => {
            // `{:#}` joins the context chain: "what we tried: why it failed".
            output::print_error(&format!("{e:#}"), config.json);
            output::failure_code()
        }
    }
}

fn parse_error(e: clap::Error, json: bool) -> ExitCode {
    use clap::error::ErrorKind;
    let is_request = matches!(e.kind(), ErrorKind::DisplayHelp | ErrorKind::DisplayVersion);
    if json && !is_request {
        let rendered = e.render().to_string();
        let message = rendered.trim().trim_start_matches("error: ");
        output::print_error(message, true);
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
