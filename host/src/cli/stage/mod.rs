//! `zfocus stage`: drive the z-stage directly. Syntax in [`args`] (clap derive), meaning in
//! [`config`], the controller reached through [`connect`], the work in [`run`], and
//! what is printed in [`output`].

use std::process::ExitCode;

use crate::cli::common::{failure_code, print_error};

pub mod args;
pub mod config;
pub mod connect;
pub mod output;
pub mod run;

pub use args::StageArgs;
pub(crate) use args::STAGE_ABOUT;

/// Runs `zfocus stage`: validate (a usage error exits `usage`), run, print.
pub fn main(args: StageArgs, usage: u8) -> ExitCode {
    let json = args.json;
    let config = match config::validate(args) {
        Ok(c) => c,
        Err(e) => {
            print_error(&e.to_string(), json);
            return ExitCode::from(usage);
        }
    };
    match run::run(&config) {
        Ok(report) => {
            output::print_report(&report, config.json);
            ExitCode::SUCCESS
        }
        Err(e) => {
            // `{:#}` joins the context chain: "what we tried: why it failed".
            print_error(&format!("{e:#}"), config.json);
            failure_code()
        }
    }
}
