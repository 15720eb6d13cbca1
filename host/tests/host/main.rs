//! Integration tests of the `zfocus` host crate, one binary with topical modules:
//! the command line end to end, and the library against the simulated rig.

mod cli;
#[cfg(feature = "sim")]
mod stage_sim;
