//! The simulator's error type.
//!
//! Every way building or running the simulated rig can fail, each naming what
//! was wrong and how to fix it. Nothing here may depend on the rig's internals.

use zfocus_protocol::{ErrorCode, Fault};

/// Why the simulated rig could not be configured, started or driven.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// A fault-injection rate is not a probability.
    #[error("{direction}.{rate} = {value} is not a probability: give a number in 0..=1 (for example 0.01 for 1%)")]
    InvalidRate {
        /// Which direction of the link, e.g. `to_host`.
        direction: &'static str,
        /// Which rate, e.g. `corrupt`.
        rate: &'static str,
        /// The value given.
        value: f64,
    },
    /// Bytes are to be delayed but the longest delay is zero.
    #[error("{name}: a delay rate of {rate} needs max_delay_us > 0")]
    ZeroDelay {
        /// Which direction, e.g. `to_host`.
        name: &'static str,
        /// The delay rate given.
        rate: f64,
    },
    /// A plant parameter is outside what the model can simulate.
    #[error("plant parameter {field} = {value} is invalid: it must be {expected}")]
    InvalidPlant {
        /// The field, e.g. `piezo.tau_us`.
        field: &'static str,
        /// The value given.
        value: f64,
        /// What it must be instead.
        expected: &'static str,
    },
    /// The pseudo-terminal pair could not be created or set up.
    #[error("could not create the pseudo-terminal for the simulated rig: {0}")]
    Pty(#[from] serialport::Error),
    /// The pseudo-terminal has no slave path to hand to the host.
    #[error("the pseudo-terminal pair has no slave device path")]
    PtyNoPath,
    /// An operating-system call failed (pty flags, wake-up socket, thread spawn).
    #[error("simulated rig I/O failed while {doing}: {source}")]
    Io {
        /// What the simulator was doing.
        doing: &'static str,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// A boot request could not be encoded (a bug: every request fits a frame).
    #[error("boot: could not encode the {command} request")]
    BootEncode {
        /// The command being encoded.
        command: &'static str,
    },
    /// The controller refused a request the simulator sent while booting.
    #[error("boot: the controller refused {command}: {code}")]
    BootRefused {
        /// The command refused.
        command: &'static str,
        /// The controller's reason.
        code: ErrorCode,
    },
    /// A fault latched while the simulator booted the rig.
    #[error("boot: fault {fault} latched during {step}; check the plant's limit switch positions against the controller's soft limits")]
    BootFault {
        /// The boot step under way.
        step: &'static str,
        /// The fault.
        fault: Fault,
    },
    /// A boot step did not finish in its time budget (virtual time).
    #[error("boot: {step} did not finish within {after_us} us of simulated time")]
    BootTimeout {
        /// The boot step under way.
        step: &'static str,
        /// The budget, us.
        after_us: u64,
    },
    /// The rig thread has stopped (it panicked or was shut down).
    #[error("the simulated rig's thread has stopped")]
    RigStopped,
    /// The vendor devices asked for cannot be emulated together on one rig.
    #[error("cannot emulate [{devices}] on one rig: {problem}")]
    DeviceSet {
        /// The devices given, as the CLI spells them, comma-separated.
        devices: String,
        /// What is wrong with the list, and what would work.
        problem: String,
    },
    /// The rig is an emulated vendor device: it has no zfocus controller to ask.
    #[error(
        "this rig emulates a vendor controller: it has no zfocus controller status or focus state"
    )]
    NoController,
}
