//! Boot: bring a fresh rig to [`BootState::HomedAtMid`] in simulated time.
//!
//! Before the port is handed out, the simulator plays a host: it sends
//! `Home{Manipulator}`, waits for the controller to finish, then `MoveTo` the middle of
//! the soft limits, feeding the watchdog with `Heartbeat`s every 100 ms of simulated
//! time. The replies and events are checked and discarded; none reaches the pty.
//! This module owns that script; it must not touch the pty or the clock.

use zfocus_firmware::Duration;
use zfocus_protocol::{
    encode, Axis, AxisStatus, Command, Event, FrameDecoder, Request, ToHost, MAX_FRAME_LEN,
};

use crate::config::{BootState, SimConfig};
use crate::engine::Engine;
use crate::error::SimError;

/// Interval between boot heartbeats, simulated time.
const HEARTBEAT_PERIOD: Duration = Duration::from_millis(100);

/// Longest any boot step may take, simulated time (homing the whole 25 mm at 1 mm/s fits).
const STEP_BUDGET: Duration = Duration::from_millis(120_000);

/// Boot requests use sequence numbers from here down, far from where hosts start.
const BOOT_SEQ_START: u16 = 0xFFF0;

/// Brings `engine` to `config.boot`.
pub(crate) fn boot(engine: &mut Engine, config: &SimConfig) -> Result<(), SimError> {
    match config.boot {
        BootState::Fresh => Ok(()),
        BootState::HomedAtMid => {
            engine.set_capture(true);
            let result = home_and_park(engine, config);
            engine.set_capture(false);
            result
        }
    }
}

fn home_and_park(engine: &mut Engine, config: &SimConfig) -> Result<(), SimError> {
    let mut script = Script {
        seq: BOOT_SEQ_START,
        decoder: FrameDecoder::new(),
    };
    script.request(
        engine,
        "Home",
        Command::Home {
            axis: Axis::Manipulator,
        },
    )?;
    script.wait(engine, "homing", |s| s.homed && !s.moving)?;

    let stepper = &config.controller.stepper;
    let nm_per_step = i64::from(stepper.nm_per_step.max(1));
    let mid = (i64::from(stepper.min_nm) + i64::from(stepper.max_nm)) / 2;
    let park_nm = i32::try_from(mid / nm_per_step * nm_per_step).unwrap_or(0);
    script.request(
        engine,
        "MoveTo",
        Command::MoveTo {
            axis: Axis::Manipulator,
            position_nm: park_nm,
        },
    )?;
    script.wait(engine, "parking at mid-travel", |s| {
        !s.moving && s.position_nm == park_nm
    })
}

/// The boot host: sequence numbers and a decoder for the controller's frames.
struct Script {
    seq: u16,
    decoder: FrameDecoder<MAX_FRAME_LEN>,
}

impl Script {
    /// Sends one request and checks its reply.
    fn request(
        &mut self,
        engine: &mut Engine,
        name: &'static str,
        body: Command,
    ) -> Result<(), SimError> {
        let seq = self.seq;
        self.seq = self.seq.wrapping_sub(1);
        let frame =
            encode(&Request { seq, body }).map_err(|_| SimError::BootEncode { command: name })?;
        engine.inject_direct(&frame);
        self.check(engine, name, Some(seq))
    }

    /// Runs in heartbeat periods until the manipulator's status satisfies `done`.
    fn wait(
        &mut self,
        engine: &mut Engine,
        step: &'static str,
        done: impl Fn(&AxisStatus) -> bool,
    ) -> Result<(), SimError> {
        let start = engine.now();
        loop {
            let status = engine.status();
            let axis = status.axes[Axis::Manipulator.index()].ok_or(SimError::BootRefused {
                command: "GetStatus",
                code: zfocus_protocol::ErrorCode::UnknownAxis,
            })?;
            if let Some(fault) = axis.fault {
                return Err(SimError::BootFault { step, fault });
            }
            if done(&axis) {
                return Ok(());
            }
            if engine.now() - start > STEP_BUDGET {
                return Err(SimError::BootTimeout {
                    step,
                    after_us: STEP_BUDGET.as_micros(),
                });
            }
            engine.run_for(HEARTBEAT_PERIOD);
            self.check(engine, step, None)?;
            self.request(engine, "Heartbeat", Command::Heartbeat)?;
        }
    }

    /// Reads the captured frames: a refusal of `seq`, or a fault event, is an error.
    fn check(
        &mut self,
        engine: &mut Engine,
        step: &'static str,
        seq: Option<u16>,
    ) -> Result<(), SimError> {
        for frame in engine.take_captured() {
            for msg in self.decoder.feed::<ToHost>(&frame) {
                match msg {
                    Ok(ToHost::Reply(reply)) if Some(reply.seq) == seq => {
                        if let Err(code) = reply.result {
                            return Err(SimError::BootRefused {
                                command: step,
                                code,
                            });
                        }
                    }
                    Ok(ToHost::Event(Event::Fault { fault, .. })) => {
                        return Err(SimError::BootFault { step, fault });
                    }
                    // Other replies, events and (impossible) bad frames are discarded.
                    _ => {}
                }
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use zfocus_protocol::Fault;

    #[test]
    fn homed_at_mid_ends_parked_with_a_clean_outbox() {
        let config = SimConfig::stepped();
        let mut engine = Engine::new(&config);
        boot(&mut engine, &config).unwrap();
        let truth = engine.truth();
        assert_eq!(truth.manipulator_nm, 12_500_000.0);
        assert!(truth.now.as_micros() > 5_000_000);
        assert!(engine.outbox_is_empty(), "boot frames never reach the host");
        assert_eq!(engine.link_stats().frames_to_host, 0);
    }

    #[test]
    fn a_homing_failure_is_reported_as_a_boot_fault() {
        // Soft limits of 1 mm give homing 1.2 mm to find a switch 3 mm away.
        let mut config = SimConfig::stepped();
        config.controller.stepper.max_nm = 1_000_000;
        let mut engine = Engine::new(&config);
        match boot(&mut engine, &config) {
            Err(SimError::BootFault { fault, .. }) => assert_eq!(fault, Fault::HomingFailed),
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn fresh_boot_does_nothing() {
        let config = SimConfig {
            boot: BootState::Fresh,
            ..SimConfig::stepped()
        };
        let mut engine = Engine::new(&config);
        boot(&mut engine, &config).unwrap();
        assert_eq!(engine.now().as_micros(), 0);
        assert_eq!(engine.truth().manipulator_nm, 3_000_000.0);
    }
}
