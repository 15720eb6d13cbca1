//! Integration tests of the `zfocus` host crate, one binary with topical modules:
//! the command line end to end, the library against the simulated rig, and frame
//! sources and writers.
//!
//! Which test lives where: a unit of one module (a parser, a numeric kernel, an error
//! message) is a `#[cfg(test)]` test beside it in `host/src`; anything that runs the
//! `zfocus` binary, or a library loop against the simulated rig (autofocus, the lock,
//! calibration, the servo), is here; the link protocol and the controller's behaviour over
//! a real pty (moves, soft limits, the watchdog, a faulty link) are the workspace's
//! end-to-end tests in `tests/tests/e2e`. What the modules here share (the binary, JSON
//! output, [`support::Scratch`] folders that clean up after a failure too, the shared
//! platform models and pipette renderer built once per binary) is in `support`.
//!
//! Clocks: every test that runs a loop in this process uses a stepped-clock rig
//! (`zfocus::sim::SimSession`), deterministic and faster than real time. The exceptions
//! are the five tests of the wall-clock path itself, where `zfocus` runs as another
//! process on `--port` and so waits on the wall clock as it does on hardware (a signal
//! during a move, a `--timeout-s` that runs out, a second reader of the port, a port
//! rig started elsewhere, `calibrate --port`): their rig runs in real time, 2 s in all.

#[cfg(feature = "sim")]
mod autofocus;
#[cfg(feature = "sim")]
mod calibrate;
mod cli;
mod cnn;
#[cfg(feature = "sim")]
mod demo;
mod frames;
#[cfg(all(feature = "sim", feature = "genicam"))]
mod genicam;
#[cfg(feature = "sim")]
mod hybrid;
mod qemu;
#[cfg(feature = "sim")]
mod safety_files;
#[cfg(feature = "sim")]
mod safety_models;
#[cfg(all(feature = "sim", unix))]
mod safety_motion;
#[cfg(all(feature = "sim", unix))]
mod serve;
#[cfg(feature = "sim")]
mod servo;
#[cfg(feature = "sim")]
mod sim_dataset;
#[cfg(feature = "sim")]
mod stage_sim;
mod support;
#[cfg(feature = "sim")]
mod track;
#[cfg(feature = "sim")]
mod vendor;
