#![doc = include_str!("../README.md")]
#![deny(unsafe_code)] // the one exception: opening ONNX Runtime in cnn::backend (SAFETY notes there)
#![warn(missing_docs)]

//! ## Layering
//! Each module, what it owns, and the modules it may use (lower ones only; no module
//! imports one that imports it). `zfocus-protocol` may be used everywhere; the firmware
//! crate is used in-process for its filter (`replay`, `hybrid`: the numbers are the
//! controller's own); `zfocus-hil-sim` only behind the `sim` feature, for the simulated
//! rig and camera. The command line lives in the binary (`src/cli`).
//!
//! | module | owns | may use |
//! | --- | --- | --- |
//! | [`units`] | host units (um, s) to and from the wire's integers | - |
//! | [`rng`] | the seeded generators | - |
//! | [`interrupt`] | Ctrl-C and SIGTERM | - |
//! | [`infile`] | taking input files safely (no fifo, a size budget) | - |
//! | [`outfile`] | writing outputs without losing a file | `interrupt` |
//! | [`table`] | the CSV syntax of every input table | `infile` |
//! | [`fit`] | whether a model suits the frames it will read | - |
//! | [`clock`] | the time a stage driver waits in (wall clock; the rig's in `sim`) | - |
//! | [`link`] | bytes, frames and retries on the port | `interrupt` |
//! | [`stage`] | the `Stage` trait in host units; what answers mean; one driver over the link, its waits on a `Clock` | `clock`, `link`, `units`, `interrupt` |
//! | [`vendor`] | PI GCS 2 and Sutter MP-285/MPC-200 drivers behind the `Stage` trait | `clock`, `link`, `stage`, `units` |
//! | [`host_loop`] | the firmware's filter and focus lock run in the host, for a rig without a zfocus controller | `stage` |
//! | [`composite`] | a rig of vendor controllers, one per axis, as one stage (and its host loop) | `autofocus`, `clock`, `host_loop`, `interrupt`, `stage`, `vendor` |
//! | [`rig_file`] | rig files (`--rig FILE`): the devices of a rig, merged with the command line | `composite`, `infile` |
//! | [`stage_json`] | the JSON shapes of the stage's answers (`stage --json`, the service) | `stage` |
//! | [`frames`] | pixels, image files, frame sources | `fit`, `infile`, `outfile`, `table` |
//! | [`camera`] | the seam between the loops and a camera they trigger; live GenICam cameras (`camera::genicam`, feature `genicam`, over aravis), their pixel formats and their clocks on the controller's | `frames`, `fit`, `rng` (tests), `stage` |
//! | [`vision`] | focus measures, the tracked region, the pipette tip | `rng` |
//! | [`depth`] | the GPR: fit, predict, model files, calibration extent | `fit`, `infile`, `rng` |
//! | [`calibrate`] | the one calibration sweep over a `Stage` and a `Camera`; focus measures of a stack into a depth model; analysis | `camera`, `depth`, `frames`, `stage`, `table`, `vision` |
//! | [`cnn`] | CNN classifiers through `ort`, their model cards | `fit`, `frames`, `infile` |
//! | [`replay`] | the controller's filter over a recorded CSV (`zfocus fuse`) | `rng`, `table` |
//! | [`hybrid`] | paper 1's hybrid GPR-CNN estimate | `calibrate`, `cnn`, `depth`, `fit`, `frames`, `replay` |
//! | [`autofocus`] | the autofocus strategies and the focus lock over a `Stage` and a `Camera` | `calibrate`, `camera`, `depth`, `fit`, `frames`, `link`, `stage`, `units`, `vision` |
//! | [`track`] | the z-tracking loop: frames -> estimates -> the controller's filter (and lock) | `camera`, `hybrid`, `stage` |
//! | [`servo`] | the pipette servo | `autofocus`, `calibrate`, `camera`, `cnn`, `fit`, `frames`, `stage`, `vision` |
//! | [`serve`] | the rig as a service: the frame loop, jobs between frames, control, the HTTP API and telemetry WebSocket (axum), the live view | `autofocus`, `camera`, `depth`, `hybrid`, `stage`, `stage_json`, `track`, `outfile`, `infile` |
//! | [`report`] | report plots | `outfile` |
//! | `sim` (feature `sim`) | the simulated-rig session: the only place a rig is spawned, its stage (on the rig's clock) and cameras, the rig's calibration sweep and servo recipe; re-exports what callers need of `zfocus-hil-sim` | `autofocus`, `calibrate`, `camera`, `clock`, `cnn`, `fit`, `frames`, `link`, `servo`, `stage` |

pub mod autofocus;
pub mod calibrate;
pub mod camera;
pub mod clock;
pub mod cnn;
pub mod composite;
pub mod depth;
pub mod fit;
pub mod frames;
pub mod host_loop;
pub mod hybrid;
pub mod infile;
pub mod interrupt;
pub mod latency;
pub mod link;
pub mod outfile;
pub mod replay;
pub mod report;
pub mod rig_file;
pub mod rng;
pub mod serve;
pub mod servo;
#[cfg(feature = "sim")]
pub mod sim;
pub mod stage;
pub mod stage_json;
pub mod table;
pub mod track;
pub mod units;
pub mod vendor;
pub mod vision;

#[cfg(test)]
mod fake_controller;

pub use link::{Link, LinkConfig, LinkCounters, LinkError};
pub use stage::{
    AxisDescription, AxisState, SerialStage, Stage, StageError, StageInfo, StageStatus,
};
pub use units::UnitError;
pub use zfocus_protocol::{Axis, AxisKind, AxisSelect, Event, Fault};
