//! `zfocus stage` syntax (clap derive). Parsing only: what the values mean and whether
//! they make sense is decided in [`super::config`], before any work starts.

use clap::{Args, Subcommand, ValueEnum};
use zfocus_protocol::Axis;

pub(crate) const STAGE_ABOUT: &str = "\
Drive the z-stage of a zfocus rig directly.

Axes:
  piezo        the piezo nanopositioner under the sample (default rig: 0..100 um,
               about 0.1 nm per DAC step); absolute, never needs homing
  manipulator  the micromanipulator's z-axis, a stepper (default rig: 0..25000 um,
               0.04 um per microstep, at most 2900 um/s); must be homed before it moves

Units: positions in micrometres (um), speeds in um/s, times in seconds. The soft
limits are the controller's (`zfocus stage info` prints them); a move outside them is
refused and nothing moves. Moving the piezo by +d moves the sample by +d, away from
the objective.

Where: --port PATH talks to a controller on a serial port (a USB serial device such as
/dev/ttyACM0, or the pty printed by `zfocus-sim serve`). --piezo pi-gcs:PATH and/or
--manipulator mp285:PATH (or mpc200:PATH) drive the lab's own vendor controllers instead:
each axis from its own device, soft limits checked here before anything is sent, the
vendor's error code and reason reported when it refuses. A vendor controller has no
zfocus watchdog: a move already sent runs to its end if this host dies. Without --port, or with --sim,
the simulated rig runs inside this process: the real controller firmware on simulated
piezo, sensor, stepper and limit switches, reached through a real pseudo-terminal
exactly as hardware is, with the manipulator homed and parked at 12500 um. It lives
only as long as the command, and runs on its stepped clock: controller time passes
while the command waits (a 12.6 s homing takes about a second), so the times printed
are the controller's and the same command gives the same numbers.

--json prints exactly one JSON object on stdout, errors included ({\"error\": \"...\"}
with a non-zero exit code).";

/// `zfocus stage`: options shared by every stage subcommand, then the subcommand.
#[derive(Debug, Args)]
pub struct StageArgs {
    /// Use the simulated rig started inside this process (the default without --port).
    #[arg(long, global = true)]
    pub sim: bool,

    /// Serial port of the controller, e.g. /dev/ttyACM0 or a pty from `zfocus-sim serve`.
    #[arg(long, global = true, value_name = "PATH")]
    pub port: Option<String>,

    /// A vendor piezo controller instead of a zfocus controller: pi-gcs:PATH (PI E-709,
    /// E-727, E-753 speaking GCS 2 at 115200 baud). May be combined with --manipulator.
    #[arg(long, global = true, value_name = "KIND:PATH")]
    pub piezo: Option<String>,

    /// A vendor manipulator controller for the z-axis: mp285:PATH (Sutter MP-285, 9600
    /// baud) or mpc200:PATH (Sutter MPC-200/325, 128000 baud). May be combined with --piezo.
    #[arg(long, global = true, value_name = "KIND:PATH")]
    pub manipulator: Option<String>,

    /// A rig file naming the controllers (see README "Rig files"): `port = "PATH"`, or
    /// `piezo = "KIND:PATH"` and `manipulator = "KIND:PATH"`. Flags win over it.
    #[arg(long = "rig", global = true, value_name = "FILE")]
    pub rig_file: Option<std::path::PathBuf>,

    /// Print exactly one JSON object on stdout, errors too ({"error": "..."}).
    #[arg(long, global = true)]
    pub json: bool,

    /// The stage subcommand.
    #[command(subcommand)]
    pub action: StageAction,
}

/// Stage subcommands.
#[derive(Debug, Subcommand)]
pub enum StageAction {
    /// Describe the rig: axes, soft limits (um), resolution, top speeds, firmware and protocol version.
    Info,
    /// Positions, targets (um), speeds (um/s), motion, homing and faults of every axis.
    Status,
    /// Move one axis to (--to-um) or by (--by-um) a distance in micrometres, and wait until it settles.
    #[command(long_about = MOVE_ABOUT)]
    Move(MoveArgs),
    /// Home an axis (manipulator: find the low limit switch and call it zero; piezo: go to 0 um).
    Home(HomeArgs),
    /// Stop one axis, or all of them (the default), and report where they stopped.
    Stop(StopArgs),
    /// Set the speed of later moves of an axis, in um/s (at most the axis's max speed from `info`).
    Speed(SpeedArgs),
    /// Clear latched faults (limit switch, watchdog, ...) once their cause is gone.
    ClearFaults,
}

const MOVE_ABOUT: &str = "\
Move one axis, then wait until it settles (or return at once with --no-wait).

--to-um X moves to the absolute position X um; --by-um D moves by D um from the axis's
present target (negative D goes toward the objective). Pass exactly one. The target
must lie within the axis's soft limits (`zfocus stage info`; default rig: piezo
0..100 um, manipulator 0..25000 um), else the controller refuses the move and nothing
moves. Values are rounded to the nearest nanometre.

Without --timeout-s the wait allows 2 s plus 1.5 times the move's duration at the
axis's present speed. With --no-wait the command returns once the move has started;
note that the controller's watchdog stops a moving axis when no host has spoken to it
for its watchdog timeout (1 s on the default rig), so long moves need a waiting host.";

/// An axis name on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum AxisArg {
    /// The piezo nanopositioner (sample stage).
    Piezo,
    /// The micromanipulator's z-axis (stepper).
    Manipulator,
}

impl From<AxisArg> for Axis {
    fn from(a: AxisArg) -> Axis {
        match a {
            AxisArg::Piezo => Axis::Piezo,
            AxisArg::Manipulator => Axis::Manipulator,
        }
    }
}

/// `zfocus stage move`.
#[derive(Debug, Args)]
pub struct MoveArgs {
    /// Axis to move.
    #[arg(long, value_enum)]
    pub axis: AxisArg,

    /// Absolute target position, um (within the axis's soft limits).
    #[arg(long, value_name = "UM", allow_negative_numbers = true)]
    pub to_um: Option<f64>,

    /// Displacement from the present target, um (negative: toward the objective).
    #[arg(long, value_name = "UM", allow_negative_numbers = true)]
    pub by_um: Option<f64>,

    /// Return once the move has started instead of waiting until it settles.
    #[arg(long)]
    pub no_wait: bool,

    /// Longest wait for the move to settle, seconds (default: from the distance and speed).
    #[arg(long, value_name = "S", allow_negative_numbers = true)]
    pub timeout_s: Option<f64>,
}

/// `zfocus stage home`.
#[derive(Debug, Args)]
pub struct HomeArgs {
    /// Axis to home.
    #[arg(long, value_enum)]
    pub axis: AxisArg,

    /// Return once homing has started instead of waiting until it is done.
    #[arg(long)]
    pub no_wait: bool,

    /// Longest wait for homing to finish, seconds.
    #[arg(
        long,
        value_name = "S",
        default_value_t = 120.0,
        allow_negative_numbers = true
    )]
    pub timeout_s: f64,
}

/// `zfocus stage stop`.
#[derive(Debug, Args)]
pub struct StopArgs {
    /// Axis to stop (default: all axes).
    #[arg(long, value_enum)]
    pub axis: Option<AxisArg>,
}

/// `zfocus stage speed`.
#[derive(Debug, Args)]
pub struct SpeedArgs {
    /// Axis whose speed is set.
    #[arg(long, value_enum)]
    pub axis: AxisArg,

    /// Speed of later moves, um/s: above 0 and at most the axis's max speed (`zfocus stage info`).
    #[arg(long, value_name = "UM_PER_S", allow_negative_numbers = true)]
    pub um_per_s: f64,
}
