//! A rig on the stepped clock with a host link open on its pty.

use std::time::Duration as WallDuration;

use zfocus::link::{Link, LinkConfig};
use zfocus_firmware::{Duration, Instant};
use zfocus_hil_sim::{SimConfig, SimRig};
use zfocus_protocol::{Answer, Axis, Command, Status};

/// A simulated rig and a host link to it.
pub struct Bench {
    pub rig: SimRig,
    pub link: Link,
}

impl Bench {
    /// The default rig (homed at mid-travel) on the stepped clock.
    pub fn new() -> Bench {
        Bench::with(SimConfig::stepped())
    }

    /// A rig built from `config`, with a link of generous timeouts (the pty answers in
    /// microseconds; the margin only matters on a loaded machine).
    pub fn with(config: SimConfig) -> Bench {
        let rig = SimRig::spawn(config).expect("rig starts");
        let link = Link::open_with(rig.port_path(), link_config()).expect("link opens");
        Bench { rig, link }
    }

    /// Status over the link.
    pub fn status(&mut self) -> Status {
        match self.link.request(Command::GetStatus) {
            Ok(Answer::Status(s)) => s,
            other => panic!("status: {other:?}"),
        }
    }

    /// Advances the rig in `step` increments, polling status over the link after each
    /// (which also feeds the watchdog), until `axis` stops moving or `limit` has passed.
    /// Returns the status that showed it stopped and the controller time it was taken.
    pub fn settle(&mut self, axis: Axis, step: Duration, limit: Duration) -> (Status, Instant) {
        let start = self.rig.now();
        loop {
            self.rig.advance(step);
            let status = self.status();
            let moving = status.axes[axis.index()].map(|a| a.moving).unwrap_or(false);
            if !moving {
                return (status, Instant::from_micros(status.now_us));
            }
            assert!(
                self.rig.now().as_micros() - start.as_micros() < limit.as_micros(),
                "{axis} still moving after {limit:?}: {status:?}"
            );
        }
    }
}

/// Link settings for the tests: the stepped clock answers at once, so a long timeout
/// costs nothing unless a frame was really lost.
pub fn link_config() -> LinkConfig {
    LinkConfig::with(WallDuration::from_millis(50), 5)
}
