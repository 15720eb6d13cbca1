#![doc = include_str!("../README.md")]
#![deny(unsafe_code)] // the one exception: the GigE Vision camera's C fill hook (gige.rs)
#![warn(missing_docs)]

//! ## Layering
//! `plant` holds the physics and may use only `std`. `peripherals` implements the
//! embedded-hal traits (and the firmware's `PositionSensor`) on top of the plant.
//! `engine` runs the real `zfocus_firmware::Controller` on those peripherals in
//! controller time, behind the `faults` injectors; `boot` scripts it to a boot state.
//! `emulate` holds vendor controllers (PI GCS 2, Sutter MP-285 and MPC-200) byte for byte
//! on the same plant, one or two of them (a piezo's and a manipulator's) per rig.
//! `rig` puts the engine (the controller's or the devices') on a thread behind one `pty`
//! per serial port, driven by the `clock`. Nothing here reaches into the firmware's
//! internals: only its public API.

mod boot;
pub mod camera;
mod clock;
mod config;
pub mod emulate;
mod engine;
mod error;
mod faults;
#[cfg(feature = "genicam")]
pub mod gige;
mod peripherals;
pub mod plant;
mod pty;
mod rig;

pub use clock::ClockMode;
pub use config::{BootState, SimConfig};
pub use engine::SimLinkStats;
pub use error::SimError;
pub use faults::{FaultInjector, FaultRates, FaultStats, LinkFaults};
pub use peripherals::{
    DriverLine, LimitSwitch, SimPin, SimSensor, SimSensorError, SimSpi, SimSpiError, SimSwitch,
};
pub use plant::{BusFaults, PlantConfig, PlantTruth};
pub use rig::{RigClock, SimRig};
