//! Vendor controllers emulated byte for byte (issue 22): a PI GCS 2 piezo controller
//! (E-709) and Sutter manipulators (MP-285, MPC-200), each on the rig's plant models.
//!
//! An emulated device is a [`Device`]: a state machine in controller time that takes the
//! bytes its UART receives, runs its motion, and hands back the bytes its UART has finished
//! sending. [`Uart`] gives every device the timing of a real serial line: a byte takes
//! `10 / baud` seconds on the wire each way (start bit, 8 data bits, stop bit), so a command
//! is acted on only once its last byte has arrived, and a reply reaches the host only once
//! its last byte has left. At 9600 baud an MP-285 move (`m` + 12 bytes + CR) takes 14.6 ms
//! to send; the host feels that as it would on the bench.
//!
//! A rig may emulate one device, or a lab's composite rig of two on one plant, each behind
//! its own pty ([`SimRig::emulate_kinds`]): a PI E-709 on the piezo and a Sutter MP-285 or
//! MPC-200 on the manipulator's z, so one camera sees what both drivers did. Two devices
//! must drive different axes ([`check_devices`]).
//!
//! This module owns the device trait, the line timing and which devices may share a rig;
//! each protocol lives in its own module and owns nothing but its device's state. Devices
//! never read a clock: the caller passes the time of every call, so a device's run is
//! deterministic.

mod engine;
pub mod mp285;
pub mod mpc200;
pub mod pi_gcs;

use std::collections::VecDeque;

use zfocus_firmware::{Duration, Instant};
use zfocus_protocol::Axis;

use crate::config::SimConfig;
use crate::error::SimError;
use crate::plant::{Plant, PlantConfig};
use crate::rig::SimRig;

pub(crate) use engine::DeviceEngine;

/// An emulated vendor controller, driven in controller time.
///
/// The caller (the emulation engine, or a test) promises non-decreasing `at` across calls,
/// calls [`Device::poll`] at or after every [`Device::poll_at`], and calls
/// [`Device::take_output`] after every call that may have produced bytes. The device moves
/// its axis in `plant` (the piezo's drive through [`crate::plant::PiezoPlant::set_code`], the
/// manipulator through the stepper's STEP/DIR/ENABLE lines), so the plant's truth is where a
/// camera sees the object.
pub trait Device: Send {
    /// Bytes the host wrote, handed to the device's line at `at` (after the link's faults).
    /// They reach the device one by one at the line's rate ([`Uart::receive`]).
    fn receive(&mut self, bytes: &[u8], at: Instant, plant: &mut Plant);

    /// Runs everything due at or before `at`: received bytes whose time has come, motion,
    /// replies. `plant`'s clock has been set to `at`.
    fn poll(&mut self, at: Instant, plant: &mut Plant);

    /// When the device next has something to do, if anything.
    fn poll_at(&self) -> Option<Instant>;

    /// Appends to `out` the bytes whose last bit has left the device's line by `at`.
    fn take_output(&mut self, at: Instant, out: &mut Vec<u8>);

    /// The device's name as the CLI spells it (`pi-e709`, `mp285`, `mpc200`).
    fn name(&self) -> &'static str;

    /// The line's baud rate.
    fn baud(&self) -> u32;
}

/// The devices that can be emulated, by their CLI names.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DeviceKind {
    /// Physik Instrumente E-709 digital piezo controller, GCS 2, 115200 baud.
    PiE709,
    /// Sutter MP-285 manipulator controller, 9600 baud.
    Mp285,
    /// Sutter MPC-200 (and MPC-325) manipulator controller, 128000 baud.
    Mpc200,
}

impl DeviceKind {
    /// Every kind, in CLI order.
    pub const ALL: [DeviceKind; 3] = [DeviceKind::PiE709, DeviceKind::Mp285, DeviceKind::Mpc200];

    /// The CLI name.
    pub fn name(self) -> &'static str {
        match self {
            DeviceKind::PiE709 => "pi-e709",
            DeviceKind::Mp285 => "mp285",
            DeviceKind::Mpc200 => "mpc200",
        }
    }

    /// Parses a CLI name.
    pub fn from_name(name: &str) -> Option<DeviceKind> {
        Self::ALL.into_iter().find(|k| k.name() == name)
    }

    /// The plant axis the device drives: the piezo (PI) or the manipulator's z (Sutter).
    pub fn axis(self) -> Axis {
        match self {
            DeviceKind::PiE709 => Axis::Piezo,
            DeviceKind::Mp285 | DeviceKind::Mpc200 => Axis::Manipulator,
        }
    }

    /// The device at power-up with its default configuration, on `plant` at `now`.
    pub fn build(self, plant: &mut Plant, now: Instant) -> Box<dyn Device> {
        match self {
            DeviceKind::PiE709 => Box::new(pi_gcs::PiE709::new(
                pi_gcs::PiE709Config::default(),
                plant,
                now,
            )),
            DeviceKind::Mp285 => {
                Box::new(mp285::Mp285::new(mp285::Mp285Config::default(), plant, now))
            }
            DeviceKind::Mpc200 => Box::new(mpc200::Mpc200::new(
                mpc200::Mpc200Config::default(),
                plant,
                now,
            )),
        }
    }
}

/// The most devices one rig emulates: one per plant axis.
pub const MAX_DEVICES: usize = 2;

/// Checks that `kinds` can be emulated together on one rig: one or two devices, no two on
/// the same axis (one piezo controller, one manipulator controller).
pub fn check_devices(kinds: &[DeviceKind]) -> Result<(), SimError> {
    let refuse = |problem: String| SimError::DeviceSet {
        devices: kinds.iter().map(|k| k.name()).collect::<Vec<_>>().join(","),
        problem,
    };
    if kinds.is_empty() {
        return Err(refuse(
            "no device given; name one, or a piezo controller and a manipulator controller, \
             e.g. pi-e709,mp285"
                .into(),
        ));
    }
    if kinds.len() > MAX_DEVICES {
        return Err(refuse(format!(
            "{} devices given, but the plant has {MAX_DEVICES} axes; give at most one piezo \
             controller (pi-e709) and one manipulator controller (mp285 or mpc200)",
            kinds.len()
        )));
    }
    for (i, a) in kinds.iter().enumerate() {
        if let Some(b) = kinds.iter().skip(i + 1).find(|b| b.axis() == a.axis()) {
            let (axis, other) = match a.axis() {
                Axis::Piezo => ("the piezo", "a manipulator controller (mp285 or mpc200)"),
                Axis::Manipulator => ("the manipulator", "the piezo controller (pi-e709)"),
            };
            return Err(refuse(format!(
                "{} and {} would both drive {axis}; keep one of them, and pair it with {other}",
                a.name(),
                b.name()
            )));
        }
    }
    Ok(())
}

impl SimRig {
    /// Starts an emulated vendor `device` behind a pty: `make` builds it on `config.plant`
    /// at time 0, on `config.clock`, behind `config.link_faults` (seeded by `config.seed`).
    /// The zfocus controller's parts of `config` (`controller`, `boot`) are not used, and
    /// [`SimRig::controller_status`] errs with [`SimError::NoController`].
    pub fn emulate(
        config: SimConfig,
        make: impl FnOnce(&mut Plant, Instant) -> Box<dyn Device> + Send + 'static,
    ) -> Result<SimRig, SimError> {
        config.validate()?;
        let mode = config.clock;
        SimRig::start(mode, config.busy_poll, move || {
            Ok(DeviceEngine::new(&config, make))
        })
    }

    /// [`SimRig::emulate`] with the `kind` of device at its defaults: the one-device case
    /// of [`SimRig::emulate_kinds`].
    pub fn emulate_kind(config: SimConfig, kind: DeviceKind) -> Result<SimRig, SimError> {
        SimRig::emulate_kinds(config, &[kind])
    }

    /// Starts one emulated device of each of `kinds`, at its defaults, all on one plant
    /// built from `config.plant` at time 0, each behind its own pty ([`SimRig::port_paths`],
    /// in the order of `kinds`; [`SimRig::port_path`] is the first's). Each device has its
    /// own line timing and its own pair of injectors at `config.link_faults`, seeded from
    /// `config.seed` and the device's place in `kinds` (the first device's seeds are those
    /// of a one-device rig). [`SimRig::link_stats`] sums the links' counters.
    ///
    /// Refuses, before any thread starts, a list [`check_devices`] refuses (empty, more
    /// than two devices, or two on one axis) and an invalid `config`.
    pub fn emulate_kinds(config: SimConfig, kinds: &[DeviceKind]) -> Result<SimRig, SimError> {
        check_devices(kinds)?;
        config.validate()?;
        let kinds = kinds.to_vec();
        let mode = config.clock;
        SimRig::start(mode, config.busy_poll, move || {
            Ok(DeviceEngine::with_devices(&config, |plant, now| {
                kinds.iter().map(|k| k.build(plant, now)).collect()
            }))
        })
    }
}

/// Bit times per byte on an 8N1 line: start, 8 data, stop.
const BITS_PER_BYTE: u64 = 10;

/// One serial line's timing, both directions: bytes in flight toward the device and from it.
#[derive(Debug, Clone)]
pub struct Uart {
    baud: u32,
    /// Bytes on their way to the device, with the time their stop bit ends.
    rx: VecDeque<(Instant, u8)>,
    /// When the receive line is next free (the end of the last queued byte).
    rx_free: Instant,
    /// Bytes the device sent, with the time their stop bit ends.
    tx: VecDeque<(Instant, u8)>,
    /// When the transmit line is next free.
    tx_free: Instant,
}

impl Uart {
    /// An idle line at `baud` (8N1).
    pub fn new(baud: u32) -> Self {
        Uart {
            baud: baud.max(1),
            rx: VecDeque::new(),
            rx_free: Instant::from_micros(0),
            tx: VecDeque::new(),
            tx_free: Instant::from_micros(0),
        }
    }

    /// The baud rate.
    pub fn baud(&self) -> u32 {
        self.baud
    }

    /// Time of `n` bytes on the wire, rounded up to the microsecond.
    pub fn bytes_time(&self, n: usize) -> Duration {
        let bits = BITS_PER_BYTE * n as u64;
        Duration::from_micros((bits * 1_000_000).div_ceil(u64::from(self.baud)))
    }

    /// The host wrote `bytes` at `at`: each arrives a byte time after the previous one
    /// (or after `at`, if the line was idle).
    pub fn receive(&mut self, bytes: &[u8], at: Instant) {
        let mut start = self.rx_free.max(at);
        for &b in bytes {
            let end = start + self.bytes_time(1);
            self.rx.push_back((end, b));
            start = end;
        }
        self.rx_free = start;
    }

    /// The next received byte, if its stop bit has ended by `at`.
    pub fn pop_received(&mut self, at: Instant) -> Option<u8> {
        match self.rx.front() {
            Some(&(t, b)) if t <= at => {
                self.rx.pop_front();
                Some(b)
            }
            _ => None,
        }
    }

    /// Drops every byte still on its way in (a device that clears its input buffer).
    pub fn discard_received(&mut self) {
        self.rx.clear();
    }

    /// The device starts sending `bytes` at `at` (after what it is already sending).
    pub fn send(&mut self, bytes: &[u8], at: Instant) {
        let mut start = self.tx_free.max(at);
        for &b in bytes {
            let end = start + self.bytes_time(1);
            self.tx.push_back((end, b));
            start = end;
        }
        self.tx_free = start;
    }

    /// Appends to `out` every sent byte whose stop bit has ended by `at`.
    pub fn take_sent(&mut self, at: Instant, out: &mut Vec<u8>) {
        while let Some(&(t, b)) = self.tx.front() {
            if t > at {
                break;
            }
            out.push(b);
            self.tx.pop_front();
        }
    }

    /// Whether the device is still sending.
    pub fn sending(&self) -> bool {
        !self.tx.is_empty()
    }

    /// The earliest time a byte completes in either direction.
    pub fn next_event(&self) -> Option<Instant> {
        [self.rx.front(), self.tx.front()]
            .into_iter()
            .flatten()
            .map(|&(t, _)| t)
            .min()
    }
}

/// The plant an emulated device runs on: the default rig's (a 100 um piezo with a 1 ms lag;
/// a 25 mm manipulator of 40 nm microsteps, limit switches at both ends).
pub fn default_plant() -> PlantConfig {
    PlantConfig::default_rig()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t(us: u64) -> Instant {
        Instant::from_micros(us)
    }

    #[test]
    fn a_byte_takes_ten_bit_times_and_bytes_queue_behind_each_other() {
        let mut u = Uart::new(9_600);
        assert_eq!(u.bytes_time(1).as_micros(), 1_042);
        assert_eq!(u.bytes_time(14).as_micros(), 14_584);
        u.receive(b"ab", t(100));
        assert_eq!(u.next_event(), Some(t(1_142)));
        assert_eq!(u.pop_received(t(1_141)), None);
        assert_eq!(u.pop_received(t(1_142)), Some(b'a'));
        assert_eq!(u.pop_received(t(2_183)), None);
        assert_eq!(u.pop_received(t(2_184)), Some(b'b'));
        // A write while the line is busy queues behind it.
        u.receive(b"c", t(0));
        u.receive(b"d", t(2_000));
        assert_eq!(u.pop_received(t(3_226)), Some(b'c'));
        assert_eq!(u.pop_received(t(4_267)), None);
        assert_eq!(u.pop_received(t(4_268)), Some(b'd'));
    }

    #[test]
    fn sent_bytes_reach_the_host_when_their_stop_bit_ends() {
        let mut u = Uart::new(115_200);
        u.send(b"OK\n", t(10));
        let mut out = Vec::new();
        u.take_sent(t(96), &mut out);
        assert!(out.is_empty());
        u.take_sent(t(97), &mut out);
        assert_eq!(out, b"O");
        u.take_sent(t(1_000), &mut out);
        assert_eq!(out, b"OK\n");
        assert!(!u.sending());
        assert_eq!(u.next_event(), None);
    }

    #[test]
    fn kinds_round_trip_their_names() {
        for k in DeviceKind::ALL {
            assert_eq!(DeviceKind::from_name(k.name()), Some(k));
        }
        assert_eq!(DeviceKind::from_name("e709"), None);
    }

    /// The refusal's problem, or none if `kinds` can share a rig.
    fn refusal(kinds: &[DeviceKind]) -> Option<(String, String)> {
        match check_devices(kinds) {
            Ok(()) => None,
            Err(SimError::DeviceSet { devices, problem }) => Some((devices, problem)),
            Err(e) => panic!("unexpected error {e}"),
        }
    }

    #[test]
    fn one_device_per_axis_may_share_a_rig_in_either_order() {
        use DeviceKind::*;
        for ok in [
            &[PiE709][..],
            &[Mp285],
            &[Mpc200],
            &[PiE709, Mp285],
            &[PiE709, Mpc200],
            &[Mp285, PiE709],
            &[Mpc200, PiE709],
        ] {
            assert_eq!(refusal(ok), None, "{ok:?}");
        }
    }

    #[test]
    fn an_empty_list_too_many_devices_or_two_on_one_axis_are_refused_by_name() {
        use DeviceKind::*;
        let (devices, problem) = refusal(&[]).unwrap();
        assert_eq!(devices, "");
        assert!(problem.contains("no device"), "{problem}");
        let (devices, problem) = refusal(&[PiE709, Mp285, Mpc200]).unwrap();
        assert_eq!(devices, "pi-e709,mp285,mpc200");
        assert!(problem.starts_with("3 devices"), "{problem}");
        let (devices, problem) = refusal(&[PiE709, PiE709]).unwrap();
        assert_eq!(devices, "pi-e709,pi-e709");
        assert!(problem.contains("both drive the piezo"), "{problem}");
        let (_, problem) = refusal(&[Mp285, Mpc200]).unwrap();
        assert!(
            problem.starts_with("mp285 and mpc200 would both drive the manipulator"),
            "{problem}"
        );
        assert!(refusal(&[Mpc200, Mpc200]).is_some());
        let shown = check_devices(&[Mp285, Mp285]).unwrap_err().to_string();
        assert!(
            shown.starts_with("cannot emulate [mp285,mp285] on one rig: "),
            "{shown}"
        );
    }

    #[test]
    fn emulate_kinds_refuses_a_bad_list_or_config_before_starting_anything() {
        for kinds in [&[][..], &[DeviceKind::Mp285, DeviceKind::Mpc200]] {
            assert!(matches!(
                SimRig::emulate_kinds(SimConfig::stepped(), kinds),
                Err(SimError::DeviceSet { .. })
            ));
        }
        let mut config = SimConfig::stepped();
        config.plant.sensor_noise_nm_rms = -1.0;
        assert!(matches!(
            SimRig::emulate_kinds(config, &[DeviceKind::PiE709, DeviceKind::Mp285]),
            Err(SimError::InvalidPlant { .. })
        ));
    }
}
