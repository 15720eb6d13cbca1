//! `zfocus sim`: frames from the simulated camera. Parse ([`args`]), validate into a
//! config ([`config`]), run ([`run`]), print ([`output`]), like the stage commands.

use std::process::ExitCode;

pub mod args;
pub mod config;
pub mod dataset;
pub mod output;
pub mod run;
pub mod shared;

/// Validates and runs `zfocus sim`, printing the outcome; returns the exit code.
pub fn main(args: args::SimArgs, usage: u8) -> ExitCode {
    let json = args.json;
    let config = match config::validate(args) {
        Ok(c) => c,
        Err(e) => {
            crate::cli::common::print_error(&e.to_string(), json);
            return ExitCode::from(usage);
        }
    };
    match run::run(&config) {
        Ok(report) => {
            output::print_report(&report, config.json);
            ExitCode::SUCCESS
        }
        Err(e) => {
            crate::cli::common::print_error(&format!("{e:#}"), config.json);
            ExitCode::FAILURE
        }
    }
}
