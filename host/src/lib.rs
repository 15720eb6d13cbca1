#![doc = include_str!("../README.md")]
#![deny(unsafe_code)] // the one exception: opening ONNX Runtime in cnn::backend (SAFETY notes there)
#![warn(missing_docs)]

//! ## Layering
//! The host may use `zfocus-protocol` everywhere, and `zfocus-hil-sim` /
//! `zfocus-firmware` only for the simulated rig behind the `sim` feature.
//! [`frames`] owns pixels and image files; [`link`] owns bytes and the port;
//! [`stage`] owns host units and the meaning of answers; [`units`] owns conversions; [`table`] owns the CSV syntax of every input table; [`camera`] is the seam between the loops and a camera they trigger; [`rng`] holds the seeded generators. The command line lives in the binary.

pub mod autofocus;
pub mod calibrate;
pub mod camera;
pub mod cnn;
pub mod depth;
pub mod fit;
pub mod frames;
pub mod hybrid;
pub mod infile;
pub mod interrupt;
pub mod link;
pub mod outfile;
pub mod replay;
pub mod report;
pub mod rng;
pub mod servo;
pub mod stage;
pub mod table;
pub mod units;
pub mod vision;

#[cfg(test)]
mod fake_controller;

pub use link::{Link, LinkConfig, LinkCounters, LinkError};
pub use stage::{
    AxisDescription, AxisState, SerialStage, Stage, StageError, StageInfo, StageStatus,
};
pub use units::UnitError;
pub use zfocus_protocol::{Axis, AxisKind, AxisSelect, Event, Fault};
