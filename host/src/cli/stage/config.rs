//! Validation of parsed arguments into a [`StageConfig`], before any work starts.
//!
//! Everything a user can get wrong on the command line is caught here, with a
//! message that names the flag and the fix. Nothing here opens a port or starts
//! the simulator.

use zfocus::composite::{DeviceSpec, SpecError};
use zfocus::units::{self, UnitError};
use zfocus::{Axis, AxisSelect};

use super::args::{StageAction, StageArgs};

/// Where the controller is.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Target {
    /// The simulated rig, started inside this process.
    Sim,
    /// A serial port.
    Port(String),
    /// Vendor controllers, one per axis (at least one).
    Vendor {
        /// The piezo's (`--piezo`).
        piezo: Option<DeviceSpec>,
        /// The manipulator's (`--manipulator`).
        manipulator: Option<DeviceSpec>,
    },
}

/// How long to wait for motion to finish.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Wait {
    /// Do not wait.
    No,
    /// Work it out from the distance and the axis's speed.
    Auto,
    /// At most this many seconds.
    Seconds(f64),
}

/// Where a move goes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Motion {
    /// To an absolute position, um.
    To(f64),
    /// By a displacement from the present target, um.
    By(f64),
}

/// A validated stage command.
#[derive(Debug, Clone, PartialEq)]
pub enum Action {
    /// Describe the rig.
    Info,
    /// Report the state.
    Status,
    /// Move an axis.
    Move {
        /// Which axis.
        axis: Axis,
        /// Where to.
        motion: Motion,
        /// Whether and how long to wait.
        wait: Wait,
    },
    /// Home an axis.
    Home {
        /// Which axis.
        axis: Axis,
        /// Whether and how long to wait.
        wait: Wait,
    },
    /// Stop axes.
    Stop {
        /// Which axes.
        axes: AxisSelect,
    },
    /// Set an axis's speed.
    Speed {
        /// Which axis.
        axis: Axis,
        /// The speed, um/s.
        um_per_s: f64,
    },
    /// Clear latched faults.
    ClearFaults,
}

/// Everything `zfocus stage` needs to run.
#[derive(Debug, Clone, PartialEq)]
pub struct StageConfig {
    /// Where the controller is.
    pub target: Target,
    /// One JSON object on stdout instead of text.
    pub json: bool,
    /// What to do.
    pub action: Action,
}

/// A command line that parses but does not make sense.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConfigError {
    /// Both --sim and --port.
    #[error(
        "--sim and --port exclude each other: pass one (without --port the simulated rig is used)"
    )]
    SimAndPort,
    /// A `--rig FILE` that cannot be used (its reason, with the file).
    #[error("{0}")]
    RigFile(String),
    /// --rig with --sim.
    #[error("--rig names a real rig; it excludes --sim")]
    RigAndSim,
    /// --piezo or --manipulator with --sim or --port.
    #[error("--piezo and --manipulator name vendor controllers; they exclude --sim and --port")]
    VendorAndPort,
    /// A vendor device spec that cannot be used.
    #[error("{flag}: {problem}")]
    Device {
        /// `--piezo` or `--manipulator`.
        flag: &'static str,
        /// What is wrong with it.
        problem: SpecError,
    },
    /// `--port ""`.
    #[error("--port needs the path of a serial port, e.g. --port /dev/ttyACM0")]
    EmptyPort,
    /// The simulator is not compiled in.
    #[error("this zfocus was built without the simulated rig (cargo feature `sim`): pass --port PATH, or rebuild with default features")]
    SimUnavailable,
    /// move without a target.
    #[error("move needs a destination: pass --to-um X (absolute) or --by-um D (relative), in micrometres")]
    NoDestination,
    /// move with two targets.
    #[error("--to-um and --by-um exclude each other: pass one")]
    TwoDestinations,
    /// --timeout-s with --no-wait.
    #[error("--timeout-s has no effect with --no-wait: drop one of them")]
    TimeoutWithoutWait,
    /// A number that cannot be used.
    #[error("{flag}: {problem}")]
    Value {
        /// The flag, e.g. "--to-um".
        flag: &'static str,
        /// What is wrong with it.
        problem: UnitError,
    },
}

/// The vendor controllers named by `--piezo` and `--manipulator`, if any.
pub fn vendor_target(
    piezo: Option<&str>,
    manipulator: Option<&str>,
) -> Result<Option<Target>, ConfigError> {
    let parse = |spec: Option<&str>, axis, flag| {
        spec.map(|s| DeviceSpec::parse(s, axis))
            .transpose()
            .map_err(|problem| ConfigError::Device { flag, problem })
    };
    let piezo = parse(piezo, Axis::Piezo, "--piezo")?;
    let manipulator = parse(manipulator, Axis::Manipulator, "--manipulator")?;
    Ok((piezo.is_some() || manipulator.is_some()).then_some(Target::Vendor { piezo, manipulator }))
}

/// Checks parsed arguments and turns them into a [`StageConfig`].
pub fn validate(mut args: StageArgs) -> Result<StageConfig, ConfigError> {
    if let Some(path) = &args.rig_file {
        if args.sim {
            return Err(ConfigError::RigAndSim);
        }
        let file = zfocus::rig_file::RigFile::read(path)
            .map_err(|e| ConfigError::RigFile(e.to_string()))?;
        // `stage` has no camera; the file's is not used.
        let mut camera = None;
        file.fill(
            &mut args.port,
            &mut args.piezo,
            &mut args.manipulator,
            &mut camera,
        );
    }
    let vendor = vendor_target(args.piezo.as_deref(), args.manipulator.as_deref())?;
    let target = match (vendor, args.sim, args.port) {
        (Some(_), true, _) | (Some(_), _, Some(_)) => return Err(ConfigError::VendorAndPort),
        (Some(vendor), ..) => vendor,
        (None, true, Some(_)) => return Err(ConfigError::SimAndPort),
        (None, _, Some(port)) if port.trim().is_empty() => return Err(ConfigError::EmptyPort),
        (None, _, Some(port)) => Target::Port(port),
        (None, _, None) if !cfg!(feature = "sim") => return Err(ConfigError::SimUnavailable),
        (None, _, None) => Target::Sim,
    };
    let action = match args.action {
        StageAction::Info => Action::Info,
        StageAction::Status => Action::Status,
        StageAction::Move(m) => {
            let motion = match (m.to_um, m.by_um) {
                (Some(_), Some(_)) => return Err(ConfigError::TwoDestinations),
                (None, None) => return Err(ConfigError::NoDestination),
                (Some(to), None) => {
                    check_um("--to-um", to)?;
                    Motion::To(to)
                }
                (None, Some(by)) => {
                    check_um("--by-um", by)?;
                    Motion::By(by)
                }
            };
            Action::Move {
                axis: m.axis.into(),
                motion,
                wait: wait(m.no_wait, m.timeout_s)?,
            }
        }
        StageAction::Home(h) => Action::Home {
            axis: h.axis.into(),
            wait: if h.no_wait {
                Wait::No
            } else {
                check_seconds(h.timeout_s)?;
                Wait::Seconds(h.timeout_s)
            },
        },
        StageAction::Stop(s) => Action::Stop {
            axes: s
                .axis
                .map_or(AxisSelect::All, |a| AxisSelect::One(a.into())),
        },
        StageAction::Speed(s) => {
            units::um_per_s_to_nm_per_s("speed", s.um_per_s).map_err(|problem| {
                ConfigError::Value {
                    flag: "--um-per-s",
                    problem,
                }
            })?;
            Action::Speed {
                axis: s.axis.into(),
                um_per_s: s.um_per_s,
            }
        }
        StageAction::ClearFaults => Action::ClearFaults,
    };
    Ok(StageConfig {
        target,
        json: args.json,
        action,
    })
}

fn wait(no_wait: bool, timeout_s: Option<f64>) -> Result<Wait, ConfigError> {
    match (no_wait, timeout_s) {
        (true, Some(_)) => Err(ConfigError::TimeoutWithoutWait),
        (true, None) => Ok(Wait::No),
        (false, None) => Ok(Wait::Auto),
        (false, Some(s)) => {
            check_seconds(s)?;
            Ok(Wait::Seconds(s))
        }
    }
}

/// The value must be finite and fit the wire's i32 nanometres.
fn check_um(flag: &'static str, um: f64) -> Result<(), ConfigError> {
    units::um_to_nm("position", um)
        .map(|_| ())
        .map_err(|problem| ConfigError::Value { flag, problem })
}

fn check_seconds(s: f64) -> Result<(), ConfigError> {
    units::seconds("timeout", s)
        .map(|_| ())
        .map_err(|problem| ConfigError::Value {
            flag: "--timeout-s",
            problem,
        })
}

#[cfg(test)]
mod tests {
    use clap::Parser;

    use super::*;
    use crate::cli::{Cli, TopCommand};

    fn parse(line: &str) -> Result<StageConfig, ConfigError> {
        let argv = std::iter::once("zfocus").chain(line.split_whitespace());
        let cli = Cli::try_parse_from(argv).expect("parses");
        match cli.command {
            TopCommand::Stage(args) => validate(args),
            #[allow(unreachable_patterns)]
            other => panic!("not a stage command: {other:?}"),
        }
    }

    #[cfg(feature = "sim")]
    #[test]
    fn the_issue_examples_validate() {
        let c = parse("stage --sim info").expect("info");
        assert_eq!(c.action, Action::Info);
        let c = parse("stage --sim move --axis piezo --to-um 50").expect("move to");
        assert_eq!(
            c.action,
            Action::Move {
                axis: Axis::Piezo,
                motion: Motion::To(50.0),
                wait: Wait::Auto
            }
        );
        let c = parse("stage --sim move --axis manipulator --by-um -250").expect("move by");
        assert_eq!(
            c.action,
            Action::Move {
                axis: Axis::Manipulator,
                motion: Motion::By(-250.0),
                wait: Wait::Auto
            }
        );
        let c = parse("stage --sim status --json").expect("status");
        assert!(c.json);
        assert_eq!(c.action, Action::Status);
        let c = parse("stage --port /dev/pts/7 status").expect("port");
        assert_eq!(c.target, Target::Port("/dev/pts/7".to_owned()));
    }

    #[cfg(feature = "sim")]
    #[test]
    fn no_port_means_the_simulator() {
        let c = parse("stage status").expect("status");
        assert_eq!(c.target, Target::Sim);
        assert!(!c.json);
    }

    #[cfg(not(feature = "sim"))]
    #[test]
    fn without_the_sim_feature_a_port_is_required() {
        assert_eq!(parse("stage status"), Err(ConfigError::SimUnavailable));
        assert_eq!(parse("stage --sim info"), Err(ConfigError::SimUnavailable));
        assert!(parse("stage --port /dev/pts/7 status").is_ok());
    }

    #[test]
    fn global_flags_go_anywhere_after_stage() {
        let c = parse("stage --json --port /dev/ttyACM0 info").expect("before");
        let d = parse("stage info --port /dev/ttyACM0 --json").expect("after");
        assert_eq!(c, d);
    }

    #[test]
    fn vendor_controllers_are_named_per_axis_and_exclude_a_port() {
        let c = parse("stage --piezo pi-gcs:/dev/pts/3 --manipulator mp285:/dev/pts/4 status")
            .expect("both");
        match c.target {
            Target::Vendor {
                piezo: Some(p),
                manipulator: Some(m),
            } => {
                assert_eq!(p.to_string(), "pi-gcs:/dev/pts/3");
                assert_eq!(m.to_string(), "mp285:/dev/pts/4");
            }
            other => panic!("{other:?}"),
        }
        let c = parse("stage --manipulator mpc200:/dev/ttyUSB1 info").expect("one");
        assert!(matches!(
            c.target,
            Target::Vendor {
                piezo: None,
                manipulator: Some(_)
            }
        ));
        assert_eq!(
            parse("stage --piezo pi-gcs:/dev/pts/3 --port /dev/pts/4 info"),
            Err(ConfigError::VendorAndPort)
        );
        let e = parse("stage --piezo mp285:/dev/pts/3 info").expect_err("wrong axis");
        assert_eq!(
            e.to_string(),
            "--piezo: `mp285:/dev/pts/3` drives the manipulator, not the piezo: pass it as --manipulator"
        );
    }

    #[test]
    fn sim_and_port_exclude_each_other() {
        let e = parse("stage --sim --port /dev/ttyACM0 info").expect_err("both");
        assert_eq!(e, ConfigError::SimAndPort);
    }

    #[test]
    fn empty_port_is_refused() {
        let cli = Cli::try_parse_from(["zfocus", "stage", "--port", "", "info"]).expect("parses");
        #[allow(irrefutable_let_patterns)]
        let TopCommand::Stage(args) = cli.command
        else {
            panic!("not a stage command")
        };
        assert_eq!(validate(args), Err(ConfigError::EmptyPort));
    }

    #[test]
    fn move_needs_exactly_one_destination() {
        assert_eq!(
            parse("stage --port /dev/ttyT0 move --axis piezo"),
            Err(ConfigError::NoDestination)
        );
        assert_eq!(
            parse("stage --port /dev/ttyT0 move --axis piezo --to-um 5 --by-um 1"),
            Err(ConfigError::TwoDestinations)
        );
        let e = parse("stage --port /dev/ttyT0 move --axis piezo").expect_err("none");
        assert_eq!(
            e.to_string(),
            "move needs a destination: pass --to-um X (absolute) or --by-um D (relative), in micrometres"
        );
    }

    #[test]
    fn numbers_must_be_finite_and_fit() {
        let e = parse("stage --port /dev/ttyT0 move --axis piezo --to-um NaN").expect_err("nan");
        assert!(matches!(
            e,
            ConfigError::Value {
                flag: "--to-um",
                problem: UnitError::NotFinite { .. }
            }
        ));
        assert_eq!(
            e.to_string(),
            "--to-um: position must be a finite number, got NaN"
        );
        let e = parse("stage --port /dev/ttyT0 move --axis piezo --by-um inf").expect_err("inf");
        assert!(matches!(
            e,
            ConfigError::Value {
                flag: "--by-um",
                ..
            }
        ));
        let e =
            parse("stage --port /dev/ttyT0 move --axis manipulator --to-um 3e6").expect_err("huge");
        assert!(matches!(
            e,
            ConfigError::Value {
                flag: "--to-um",
                problem: UnitError::Unrepresentable { .. }
            }
        ));
    }

    #[test]
    fn timeouts_must_be_positive_and_need_a_wait() {
        let e = parse("stage --port /dev/ttyT0 move --axis piezo --to-um 1 --timeout-s 0")
            .expect_err("zero");
        assert!(matches!(
            e,
            ConfigError::Value {
                flag: "--timeout-s",
                problem: UnitError::NotPositive { .. }
            }
        ));
        let e = parse("stage --port /dev/ttyT0 move --axis piezo --to-um 1 --timeout-s -2")
            .expect_err("neg");
        assert!(matches!(
            e,
            ConfigError::Value {
                flag: "--timeout-s",
                ..
            }
        ));
        assert_eq!(
            parse("stage --port /dev/ttyT0 move --axis piezo --to-um 1 --no-wait --timeout-s 3"),
            Err(ConfigError::TimeoutWithoutWait)
        );
        let c = parse("stage --port /dev/ttyT0 move --axis piezo --to-um 1 --timeout-s 2.5")
            .expect("ok");
        assert!(matches!(
            c.action,
            Action::Move {
                wait: Wait::Seconds(2.5),
                ..
            }
        ));
        let c = parse("stage --port /dev/ttyT0 move --axis piezo --to-um 1 --no-wait").expect("ok");
        assert!(matches!(c.action, Action::Move { wait: Wait::No, .. }));
        let c = parse("stage --port /dev/ttyT0 home --axis manipulator").expect("home");
        assert_eq!(
            c.action,
            Action::Home {
                axis: Axis::Manipulator,
                wait: Wait::Seconds(120.0)
            }
        );
        let e = parse("stage --port /dev/ttyT0 home --axis manipulator --timeout-s nan")
            .expect_err("nan");
        assert!(matches!(
            e,
            ConfigError::Value {
                flag: "--timeout-s",
                ..
            }
        ));
    }

    #[test]
    fn speed_must_be_positive() {
        let c = parse("stage --port /dev/ttyT0 speed --axis piezo --um-per-s 250").expect("speed");
        assert_eq!(
            c.action,
            Action::Speed {
                axis: Axis::Piezo,
                um_per_s: 250.0
            }
        );
        for bad in ["0", "-5", "nan", "1e-9"] {
            let e = parse(&format!(
                "stage --port /dev/ttyT0 speed --axis piezo --um-per-s {bad}"
            ))
            .expect_err("bad speed");
            assert!(
                matches!(
                    e,
                    ConfigError::Value {
                        flag: "--um-per-s",
                        ..
                    }
                ),
                "{bad}: {e:?}"
            );
        }
        let e = parse("stage --port /dev/ttyT0 speed --axis piezo --um-per-s -5").expect_err("neg");
        assert_eq!(
            e.to_string(),
            "--um-per-s: speed must be above zero, got -5"
        );
    }

    #[test]
    fn stop_defaults_to_all_axes() {
        assert_eq!(
            parse("stage --port /dev/ttyT0 stop").map(|c| c.action),
            Ok(Action::Stop {
                axes: AxisSelect::All
            })
        );
        assert_eq!(
            parse("stage --port /dev/ttyT0 stop --axis piezo").map(|c| c.action),
            Ok(Action::Stop {
                axes: AxisSelect::One(Axis::Piezo)
            })
        );
    }

    #[test]
    fn clap_rejects_unknown_axes_and_garbage_numbers() {
        assert!(
            Cli::try_parse_from(["zfocus", "stage", "move", "--axis", "x", "--to-um", "1"])
                .is_err()
        );
        assert!(Cli::try_parse_from([
            "zfocus", "stage", "move", "--axis", "piezo", "--to-um", "abc"
        ])
        .is_err());
        assert!(Cli::try_parse_from(["zfocus", "stage", "move", "--to-um", "1"]).is_err());
    }
}
