//! Every message that crosses the wire, with its units.
//!
//! Enums only ever grow at the end (postcard encodes a variant by its index),
//! so older peers keep decoding the messages they know.

use serde::{Deserialize, Serialize};

use crate::error::{ErrorCode, Fault, FaultSet};

/// Largest postcard payload of any message, before CRC and COBS (asserted in tests).
pub const MAX_PAYLOAD_LEN: usize = 96;

/// A motion axis of the rig.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Axis {
    /// The piezo nanopositioner under the sample (about 100 um, sub-nanometre DAC steps).
    Piezo,
    /// The micromanipulator's z-axis (stepper motor, 25 mm, 40 nm microsteps).
    Manipulator,
}

impl Axis {
    /// Every axis, in wire order.
    pub const ALL: [Axis; 2] = [Axis::Piezo, Axis::Manipulator];

    /// Index of the axis in [`Axis::ALL`] and in per-axis arrays.
    pub const fn index(self) -> usize {
        match self {
            Axis::Piezo => 0,
            Axis::Manipulator => 1,
        }
    }

    /// Lower-case name used on the command line and in JSON.
    pub const fn name(self) -> &'static str {
        match self {
            Axis::Piezo => "piezo",
            Axis::Manipulator => "manipulator",
        }
    }
}

impl core::fmt::Display for Axis {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(self.name())
    }
}

/// Which axes a [`Command::Stop`] applies to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum AxisSelect {
    /// One axis.
    One(Axis),
    /// Every axis the controller drives.
    All,
}

/// Host -> controller: one command with its sequence number.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Request {
    /// Sequence number chosen by the host; a retransmission reuses it and is
    /// answered from the controller's cache without being executed again.
    pub seq: u16,
    /// What to do.
    pub body: Command,
}

/// What the host asks the controller to do.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Command {
    /// Open a session: the host's protocol version. Answered with [`Answer::Hello`].
    Hello {
        /// The host's [`crate::PROTOCOL_VERSION`].
        protocol_version: u16,
    },
    /// Describe the rig. Answered with [`Answer::Info`].
    GetInfo,
    /// Report positions, motion and faults. Answered with [`Answer::Status`].
    GetStatus,
    /// Move an axis to an absolute position. Rejected whole, with no motion,
    /// if the target is outside the soft limits.
    MoveTo {
        /// Axis to move.
        axis: Axis,
        /// Target position, nm.
        position_nm: i32,
    },
    /// Move an axis relative to its current target. Rejected whole if the
    /// result would be outside the soft limits.
    MoveBy {
        /// Axis to move.
        axis: Axis,
        /// Displacement, nm.
        delta_nm: i32,
    },
    /// Set the speed of subsequent moves (piezo: slew rate; stepper: cruise speed).
    SetSpeed {
        /// Axis whose speed is set.
        axis: Axis,
        /// Speed, nm/s; must be in `1..=max_speed_nm_per_s` of [`AxisInfo`].
        nm_per_s: u32,
    },
    /// Stop motion now (the stepper decelerates no further than its step
    /// rate allows; the piezo holds its present setpoint).
    Stop {
        /// Axes to stop.
        axis: AxisSelect,
    },
    /// Find the axis's home reference (the stepper's low limit switch) and
    /// call it zero. The piezo is absolute and needs no homing: it moves to 0.
    Home {
        /// Axis to home.
        axis: Axis,
    },
    /// Clear latched faults, once their cause is gone.
    ClearFaults,
    /// Keep the link watchdog fed; does nothing else.
    Heartbeat,
    // Appended later by the depth-fusion work: `Measurement { .. }`, `FocusLock { .. }`.
}

/// Controller -> host: the answer to one [`Request`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Reply {
    /// The request's sequence number.
    pub seq: u16,
    /// The answer, or why the command was refused.
    pub result: Result<Answer, ErrorCode>,
}

/// A successful answer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Answer {
    /// The session is open.
    Hello {
        /// The controller's protocol version.
        protocol_version: u16,
        /// The controller's firmware version.
        firmware: FirmwareVersion,
    },
    /// The rig's description.
    Info(RigInfo),
    /// The rig's present state.
    Status(Status),
    /// The command was accepted (motion commands: the move has started).
    Ack,
}

/// Everything the controller sends: replies and unsolicited events.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum ToHost {
    /// Answer to a request.
    Reply(Reply),
    /// Something happened that nobody asked about.
    Event(Event),
}

/// Unsolicited news from the controller.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Event {
    /// An axis finished its move and settled.
    MoveDone {
        /// The axis.
        axis: Axis,
        /// Where it settled, nm.
        position_nm: i32,
    },
    /// The host was silent for longer than the watchdog timeout while an
    /// axis moved; every axis was stopped.
    WatchdogStop {
        /// Controller time of the stop, us.
        at_us: u64,
    },
    /// A fault was latched on an axis and its motion stopped.
    Fault {
        /// The axis.
        axis: Axis,
        /// The fault.
        fault: Fault,
    },
    /// Homing finished; the axis's position is now referenced to its home.
    Homed {
        /// The axis.
        axis: Axis,
    },
}

/// Semantic version of the controller firmware.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct FirmwareVersion {
    /// Major version.
    pub major: u8,
    /// Minor version.
    pub minor: u8,
    /// Patch version.
    pub patch: u8,
}

impl core::fmt::Display for FirmwareVersion {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "{}.{}.{}", self.major, self.minor, self.patch)
    }
}

/// How an axis is driven.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum AxisKind {
    /// Piezo nanopositioner on a DAC with a position sensor.
    Piezo,
    /// Stepper motor with STEP/DIR and limit switches.
    Stepper,
}

/// Static description of one axis.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct AxisInfo {
    /// Which axis.
    pub axis: Axis,
    /// How it is driven.
    pub kind: AxisKind,
    /// Lower soft limit, nm.
    pub min_nm: i32,
    /// Upper soft limit, nm.
    pub max_nm: i32,
    /// Smallest commandable increment, picometres (piezo: one DAC LSB; stepper: one microstep).
    pub resolution_pm: u32,
    /// Highest speed `SetSpeed` accepts, nm/s.
    pub max_speed_nm_per_s: u32,
    /// Whether the axis must be homed before it accepts moves.
    pub needs_homing: bool,
}

/// Static description of the rig.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct RigInfo {
    /// Firmware version.
    pub firmware: FirmwareVersion,
    /// Protocol version.
    pub protocol_version: u16,
    /// The axes, indexed by [`Axis::index`]; `None` where the controller has no such axis.
    pub axes: [Option<AxisInfo>; 2],
    /// Host silence after which moving axes are stopped, us.
    pub watchdog_timeout_us: u32,
}

/// Present state of one axis.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct AxisStatus {
    /// Measured position, nm (piezo: sensor readback; stepper: step count).
    pub position_nm: i32,
    /// Where the present or last move is going, nm.
    pub target_nm: i32,
    /// Speed used for moves, nm/s.
    pub speed_nm_per_s: u32,
    /// A move (or homing) is in progress.
    pub moving: bool,
    /// The axis is referenced (always true for the piezo).
    pub homed: bool,
    /// Latched fault, if any; the axis refuses moves until `ClearFaults`.
    pub fault: Option<Fault>,
}

/// Present state of the rig.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Status {
    /// Controller clock, us since boot.
    pub now_us: u64,
    /// The axes, indexed by [`Axis::index`]; `None` where the controller has no such axis.
    pub axes: [Option<AxisStatus>; 2],
    /// Every latched fault, on any axis or the link.
    pub faults: FaultSet,
    /// Link counters since boot.
    pub link: LinkStats,
}

/// Counters of the controller's receive path.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct LinkStats {
    /// Frames decoded and handled.
    pub frames_ok: u32,
    /// Frames whose CRC did not match.
    pub crc_errors: u32,
    /// Frames longer than the receive buffer, or with broken COBS.
    pub bad_frames: u32,
    /// Frames with a good CRC whose payload did not decode.
    pub undecodable: u32,
    /// Retransmissions answered from the reply cache.
    pub retransmissions: u32,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn axis_index_matches_all() {
        for (i, a) in Axis::ALL.iter().enumerate() {
            assert_eq!(a.index(), i);
        }
    }
}
