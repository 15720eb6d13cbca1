//! Integration tests of the `zfocus` host crate, one binary with topical modules:
//! the command line end to end, the library against the simulated rig, and frame
//! sources and writers.

#[cfg(feature = "sim")]
mod autofocus;
#[cfg(feature = "sim")]
mod calibrate;
mod cli;
mod cnn;
#[cfg(feature = "sim")]
mod demo;
mod frames;
#[cfg(feature = "sim")]
mod hybrid;
#[cfg(feature = "sim")]
mod safety_files;
#[cfg(feature = "sim")]
mod safety_models;
#[cfg(all(feature = "sim", unix))]
mod safety_motion;
#[cfg(feature = "sim")]
mod servo;
#[cfg(feature = "sim")]
mod sim_dataset;
#[cfg(feature = "sim")]
mod stage_sim;
mod support;
#[cfg(feature = "sim")]
mod track;
