//! `zfocus`: the command line. See `zfocus --help` and the crate README.

#![forbid(unsafe_code)]
#![warn(missing_docs)]

use std::process::ExitCode;

mod cli;

fn main() -> ExitCode {
    cli::main(std::env::args_os().collect())
}
