//! [`DeviceEngine`]: emulated vendor devices on the rig's one plant, each behind its own
//! faulty line, advanced event by event in controller time, as [`crate::engine`] runs the
//! zfocus controller. The rig thread ([`crate::SimRig`]) puts each device behind its own pty
//! on either clock.
//!
//! A lab's composite rig is a PI E-709 on the piezo and a Sutter MP-285 or MPC-200 on the
//! manipulator's z: two devices, two serial lines, one plant a camera sees. Each device is a
//! port: the device, its two link fault injectors and its output for the host. Events are
//! every port's own ([`Device::poll_at`]: a byte arriving, a motion step, a reply byte
//! leaving) and the release of bytes a port's fault injector held back; they merge into one
//! loop in time order, and at one instant the ports run in port order, so a run is
//! deterministic. The devices share the plant but not its axes (see
//! [`super::check_devices`]): the PI moves the piezo's drive, the Sutter the stepper.
//!
//! This module owns that event loop and the ports; the protocols stay in their devices.

use zfocus_firmware::{Duration, Instant};

use crate::config::{SeedSource, SimConfig};
use crate::engine::SimLinkStats;
use crate::faults::{FaultInjector, FaultStats};
use crate::plant::{BusFaults, Plant};
use crate::rig::{RigEngine, Snapshot};

use super::Device;

/// How many times a device may ask to be polled again at the same instant before the
/// engine moves it on by a microsecond (a device bug must not hang the rig).
const MAX_POLLS_PER_INSTANT: u32 = 16;

/// Spreads the fault seeds of the ports after the first (the 64-bit golden ratio, the
/// SplitMix64 increment): distinct for every port, the same on every run.
const PORT_SEED_STEP: u64 = 0x9E37_79B9_7F4A_7C15;

/// The seed of port `index`'s injector in one direction, from the rig's seed `base` for
/// that direction: port 0 keeps `base`, so a one-device rig runs as it always has.
fn port_seed(base: u64, index: usize) -> u64 {
    base.wrapping_add((index as u64).wrapping_mul(PORT_SEED_STEP))
}

/// One emulated device and its faulty line: what one pty reaches.
struct Port {
    device: Box<dyn Device>,
    to_device: FaultInjector,
    to_host: FaultInjector,
    /// Bytes released toward the host, not yet written to the pty.
    outbox: Vec<u8>,
    /// This port's frame, overflow and stall counters (the injectors keep their own).
    stats: SimLinkStats,
    /// Instant the device was polled last, and how often.
    last_poll: Option<(Instant, u32)>,
}

impl Port {
    /// The earliest time something is due on this port, if anything is pending.
    fn next_event(&self) -> Option<Instant> {
        [
            self.device.poll_at(),
            self.to_device.next_release(),
            self.to_host.next_release(),
        ]
        .into_iter()
        .flatten()
        .min()
    }

    /// Whether the device has been polled at `at` as often as it may be.
    fn stalled_at(&self, at: Instant) -> bool {
        matches!(self.last_poll, Some((t, n)) if t == at && n >= MAX_POLLS_PER_INSTANT)
    }

    /// When this port's next event runs, no earlier than `now`: a device stalled at that
    /// instant is moved on by a microsecond. The flag says it was.
    fn event_time(&self, now: Instant) -> Option<(Instant, bool)> {
        let at = self.next_event()?.max(now);
        if self.stalled_at(at) {
            Some((at + Duration::from_micros(1), true))
        } else {
            Some((at, false))
        }
    }

    /// Runs what is due on this port at `at`: bytes the line releases to the device, the
    /// device's poll if it is due (and not stalled), and its output onto the line.
    fn step(&mut self, at: Instant, plant: &mut Plant, inbound: &mut Vec<u8>, sent: &mut Vec<u8>) {
        // Decided before the device takes its bytes, which may move its `poll_at`.
        let poll_due = self.device.poll_at().is_some_and(|t| t <= at) && !self.stalled_at(at);
        inbound.clear();
        if self.to_device.release_into(at, inbound) > 0 {
            self.device.receive(inbound, at, plant);
        }
        if poll_due {
            self.last_poll = match self.last_poll {
                Some((t, n)) if t == at => Some((t, n.saturating_add(1))),
                _ => Some((at, 1)),
            };
            self.device.poll(at, plant);
        }
        sent.clear();
        self.device.take_output(at, sent);
        if !sent.is_empty() {
            self.stats.frames_to_host += 1;
            self.to_host.push(sent, at);
        }
        self.to_host.release_into(at, &mut self.outbox);
    }

    /// The counters of this port's line.
    fn link_stats(&self) -> SimLinkStats {
        SimLinkStats {
            to_controller: self.to_device.stats(),
            to_host: self.to_host.stats(),
            ..self.stats
        }
    }
}

/// Emulated devices, one per port, on one plant.
pub(crate) struct DeviceEngine {
    ports: Vec<Port>,
    plant: Plant,
    now: Instant,
    /// Scratch for the bytes a line releases toward its device.
    inbound: Vec<u8>,
    /// Scratch for the bytes a device finished sending.
    sent: Vec<u8>,
}

impl DeviceEngine {
    /// Builds the plant at time 0 and one device on it with `make`, on port 0.
    pub(crate) fn new(
        config: &SimConfig,
        make: impl FnOnce(&mut Plant, Instant) -> Box<dyn Device>,
    ) -> Self {
        Self::with_devices(config, |plant, now| vec![make(plant, now)])
    }

    /// Builds the plant at time 0 and the devices on it with `make`, one port each in the
    /// order given. Every port has its own pair of injectors at `config.link_faults`; port
    /// `i`'s seeds are the rig's ([`SimConfig::seed`]) spread by `i` (port 0's are the rig's
    /// own, as a one-device rig's always were).
    pub(crate) fn with_devices(
        config: &SimConfig,
        make: impl FnOnce(&mut Plant, Instant) -> Vec<Box<dyn Device>>,
    ) -> Self {
        let mut plant = Plant::new(&config.plant);
        let now = Instant::from_micros(0);
        let to_device_seed = config.seed_for(SeedSource::ToController);
        let to_host_seed = config.seed_for(SeedSource::ToHost);
        let ports = make(&mut plant, now)
            .into_iter()
            .enumerate()
            .map(|(i, device)| Port {
                device,
                to_device: FaultInjector::new(
                    config.link_faults.to_controller,
                    port_seed(to_device_seed, i),
                ),
                to_host: FaultInjector::new(config.link_faults.to_host, port_seed(to_host_seed, i)),
                outbox: Vec::with_capacity(1024),
                stats: SimLinkStats::default(),
                last_poll: None,
            })
            .collect();
        DeviceEngine {
            ports,
            plant,
            now,
            inbound: Vec::with_capacity(256),
            sent: Vec::with_capacity(256),
        }
    }

    /// The counters of port `port`'s line; none for a port that does not exist.
    #[cfg(test)]
    pub(crate) fn port_link_stats(&self, port: usize) -> Option<SimLinkStats> {
        self.ports.get(port).map(Port::link_stats)
    }

    /// The time of the next event over every port, counting each stalled device moved on.
    fn next_step(&mut self) -> Option<Instant> {
        let now = self.now;
        let at = self
            .ports
            .iter()
            .filter_map(|p| p.event_time(now))
            .map(|(t, _)| t)
            .min()?;
        for port in &mut self.ports {
            if port.event_time(now) == Some((at, true)) {
                port.stats.stalled_polls += 1;
            }
        }
        Some(at)
    }

    /// Runs every port at `at`, in port order.
    fn step(&mut self, at: Instant) {
        self.now = at;
        self.plant.set_now(at);
        for port in &mut self.ports {
            port.step(at, &mut self.plant, &mut self.inbound, &mut self.sent);
        }
    }
}

/// `a` and `b` added up, counter by counter.
fn sum_faults(a: FaultStats, b: FaultStats) -> FaultStats {
    FaultStats {
        bytes_in: a.bytes_in.saturating_add(b.bytes_in),
        bytes_out: a.bytes_out.saturating_add(b.bytes_out),
        dropped: a.dropped.saturating_add(b.dropped),
        corrupted: a.corrupted.saturating_add(b.corrupted),
        delayed: a.delayed.saturating_add(b.delayed),
    }
}

/// `a` and `b` added up, counter by counter.
fn sum_links(a: SimLinkStats, b: SimLinkStats) -> SimLinkStats {
    SimLinkStats {
        to_controller: sum_faults(a.to_controller, b.to_controller),
        to_host: sum_faults(a.to_host, b.to_host),
        frames_to_host: a.frames_to_host.saturating_add(b.frames_to_host),
        host_overflow_bytes: a.host_overflow_bytes.saturating_add(b.host_overflow_bytes),
        stalled_polls: a.stalled_polls.saturating_add(b.stalled_polls),
    }
}

impl RigEngine for DeviceEngine {
    fn ports(&self) -> usize {
        self.ports.len()
    }

    fn now(&self) -> Instant {
        self.now
    }

    fn receive(&mut self, port: usize, bytes: &[u8]) {
        if let Some(p) = self.ports.get_mut(port) {
            p.to_device.push(bytes, self.now);
        }
        self.run_until(self.now, usize::MAX);
    }

    fn run_until(&mut self, until: Instant, budget: usize) -> bool {
        let mut events = 0usize;
        while let Some(at) = self.next_step() {
            if at > until {
                break;
            }
            if events >= budget {
                return false;
            }
            self.step(at);
            events += 1;
        }
        if until > self.now {
            self.now = until;
            self.plant.set_now(until);
        }
        true
    }

    fn next_event(&self) -> Option<Instant> {
        self.ports.iter().filter_map(Port::next_event).min()
    }

    fn outbox(&mut self, port: usize) -> Option<&mut Vec<u8>> {
        self.ports.get_mut(port).map(|p| &mut p.outbox)
    }

    fn outbox_is_empty(&self) -> bool {
        self.ports.iter().all(|p| p.outbox.is_empty())
    }

    fn count_overflow(&mut self, port: usize, bytes: usize) {
        if let Some(p) = self.ports.get_mut(port) {
            p.stats.host_overflow_bytes = p.stats.host_overflow_bytes.saturating_add(bytes as u64);
        }
    }

    /// The plant's truth, and the link counters summed over every port.
    fn snapshot(&mut self) -> Snapshot {
        Snapshot {
            truth: self.plant.truth(),
            controller: None,
            link: self
                .ports
                .iter()
                .map(Port::link_stats)
                .fold(SimLinkStats::default(), sum_links),
        }
    }

    fn set_bus_faults(&mut self, faults: BusFaults) {
        self.plant.bus_faults = faults;
    }
}

#[cfg(test)]
mod tests {
    //! The composite-rig tests rely on these protocol facts, each from its device module's
    //! sources: PI GCS 2 (E-709, `pi_gcs.rs`) `POS? 1` LF answers `1=` and the position in um
    //! with six decimals, then LF; `SVO 1 1` and `MOV 1 <um>` answer nothing; `ERR?` answers
    //! the error code, then LF. Sutter MP-285 (manual Appendix D, `mp285.rs`) `c` CR answers
    //! X, Y, Z as little-endian i32 microstep counts (25 per um) and CR; `m` + X, Y, Z + CR
    //! answers CR when the move is done, at the power-up 200 um/s.

    use super::*;
    use crate::emulate::{DeviceKind, Uart};
    use crate::faults::{FaultRates, LinkFaults};

    /// Answers every received byte with its upper-case self after a 100 us delay, and
    /// moves the piezo's drive to 1000 codes per `m`.
    struct Echo {
        uart: Uart,
        due: Vec<(Instant, u8)>,
    }

    impl Device for Echo {
        fn receive(&mut self, bytes: &[u8], at: Instant, _plant: &mut Plant) {
            self.uart.receive(bytes, at);
        }
        fn poll(&mut self, at: Instant, plant: &mut Plant) {
            while let Some(b) = self.uart.pop_received(at) {
                if b == b'm' {
                    plant.piezo.set_code(1_000, at.as_micros());
                }
                self.due
                    .push((at + Duration::from_micros(100), b.to_ascii_uppercase()));
            }
            let (now, later): (Vec<_>, Vec<_>) = self.due.drain(..).partition(|d| d.0 <= at);
            self.due = later;
            for (_, b) in now {
                self.uart.send(&[b], at);
            }
        }
        fn poll_at(&self) -> Option<Instant> {
            self.due
                .iter()
                .map(|d| d.0)
                .chain(self.uart.next_event())
                .min()
        }
        fn take_output(&mut self, at: Instant, out: &mut Vec<u8>) {
            self.uart.take_sent(at, out);
        }
        fn name(&self) -> &'static str {
            "echo"
        }
        fn baud(&self) -> u32 {
            self.uart.baud()
        }
    }

    fn engine(faults: LinkFaults) -> DeviceEngine {
        let config = SimConfig {
            link_faults: faults,
            ..SimConfig::stepped()
        };
        DeviceEngine::new(&config, |_, _| {
            Box::new(Echo {
                uart: Uart::new(10_000),
                due: Vec::new(),
            })
        })
    }

    /// What port `port` has sent the host so far (left in its outbox).
    fn sent(e: &mut DeviceEngine, port: usize) -> Vec<u8> {
        e.outbox(port).map(|o| o.clone()).unwrap_or_default()
    }

    fn t(us: u64) -> Instant {
        Instant::from_micros(us)
    }

    #[test]
    fn bytes_take_the_line_time_both_ways_and_drive_the_plant() {
        let mut e = engine(LinkFaults::NONE);
        assert_eq!(e.ports(), 1);
        e.receive(0, b"am");
        assert!(sent(&mut e, 0).is_empty(), "nothing arrives in zero time");
        // 'a' arrives at 1000 us, its echo is due at 1100 and leaves at 2100.
        e.run_until(Instant::from_micros(2_099), usize::MAX);
        assert!(sent(&mut e, 0).is_empty());
        e.run_until(Instant::from_micros(2_100), usize::MAX);
        assert_eq!(sent(&mut e, 0), b"A");
        e.run_until(Instant::from_micros(10_000), usize::MAX);
        assert_eq!(sent(&mut e, 0), b"AM");
        let truth = e.snapshot().truth;
        assert_eq!(truth.piezo_dac_code, 1_000);
        assert_eq!(truth.now.as_micros(), 10_000);
    }

    #[test]
    fn the_link_faults_apply_to_an_emulated_device_too() {
        let mut e = engine(LinkFaults::both(FaultRates {
            drop: 1.0,
            ..FaultRates::NONE
        }));
        e.receive(0, b"abc");
        e.run_until(Instant::from_micros(50_000), usize::MAX);
        assert!(sent(&mut e, 0).is_empty());
        assert_eq!(e.snapshot().link.to_controller.dropped, 3);
        // Bytes for a port that does not exist go nowhere.
        e.receive(1, b"abc");
        assert!(e.outbox(1).is_none());
        assert_eq!(e.snapshot().link.to_controller.bytes_in, 3);
    }

    /// One 8N1 byte at 115200 baud (the E-709's line), rounded up: 86.8 us.
    const PI_BYTE_US: u64 = 87;
    /// One 8N1 byte at 9600 baud (the MP-285's line), rounded up: 1041.7 us.
    const MP285_BYTE_US: u64 = 1_042;
    /// The MP-285's power-up X and Y counts (12.5 mm * 25 per um) and Z (the plant's 3 mm).
    const MP285_X0: i32 = 312_500;
    const MP285_Z0: i32 = 75_000;

    fn composite(faults: LinkFaults, kinds: &[DeviceKind]) -> DeviceEngine {
        let config = SimConfig {
            link_faults: faults,
            ..SimConfig::stepped()
        };
        DeviceEngine::with_devices(&config, |plant, now| {
            kinds.iter().map(|k| k.build(plant, now)).collect()
        })
    }

    /// An MP-285 frame: `cmd`, the three counts little-endian, CR (`c` replies without `cmd`).
    fn mp285_frame(cmd: Option<u8>, p: [i32; 3]) -> Vec<u8> {
        let mut f: Vec<u8> = cmd.into_iter().collect();
        for v in p {
            f.extend(v.to_le_bytes());
        }
        f.push(b'\r');
        f
    }

    #[test]
    fn each_device_answers_on_its_own_port_at_its_own_baud_rate() {
        let mut e = composite(LinkFaults::NONE, &[DeviceKind::PiE709, DeviceKind::Mp285]);
        assert_eq!(e.ports(), 2);
        e.receive(0, b"POS? 1\n");
        e.receive(1, b"c\r");
        // The PI: 7 bytes in, then `1=0.000000` LF, 11 bytes out, at 87 us a byte.
        let pi_done = (7 + 11) * PI_BYTE_US;
        e.run_until(t(pi_done - 1), usize::MAX);
        assert_eq!(sent(&mut e, 0).len(), 10);
        e.run_until(t(pi_done), usize::MAX);
        assert_eq!(sent(&mut e, 0), b"1=0.000000\n");
        // The MP-285: 2 bytes in, 13 out, at 1042 us a byte; its first byte has not left.
        assert!(sent(&mut e, 1).is_empty());
        e.run_until(t(3 * MP285_BYTE_US - 1), usize::MAX);
        assert!(sent(&mut e, 1).is_empty());
        e.run_until(t(3 * MP285_BYTE_US), usize::MAX);
        assert_eq!(sent(&mut e, 1).len(), 1);
        e.run_until(t(15 * MP285_BYTE_US - 1), usize::MAX);
        assert_eq!(sent(&mut e, 1).len(), 12);
        e.run_until(t(15 * MP285_BYTE_US), usize::MAX);
        let position = mp285_frame(None, [MP285_X0, MP285_X0, MP285_Z0]);
        assert_eq!(sent(&mut e, 1), position);
        assert_eq!(
            sent(&mut e, 0),
            b"1=0.000000\n",
            "nothing else on the PI's port"
        );
        // Each line counts its own bytes; the snapshot sums them.
        let (pi, mp) = (e.port_link_stats(0).unwrap(), e.port_link_stats(1).unwrap());
        assert_eq!((pi.to_controller.bytes_in, pi.to_host.bytes_in), (7, 11));
        assert_eq!((mp.to_controller.bytes_in, mp.to_host.bytes_in), (2, 13));
        let link = e.snapshot().link;
        assert_eq!(
            (link.to_controller.bytes_in, link.to_host.bytes_in),
            (9, 24)
        );
        assert_eq!(link.frames_to_host, pi.frames_to_host + mp.frames_to_host);
        assert!(e.port_link_stats(2).is_none());
    }

    #[test]
    fn the_pi_moves_the_piezo_and_the_mp285_the_manipulator_of_one_plant() {
        let mut e = composite(LinkFaults::NONE, &[DeviceKind::PiE709, DeviceKind::Mp285]);
        let before = e.snapshot().truth;
        assert_eq!((before.piezo_nm, before.manipulator_nm), (0.0, 3_000_000.0));
        // Z +100 um = 2500 microsteps at 200 um/s: a step every 200 us for 500 ms, from the
        // moment the frame's 14th byte has arrived.
        let z = MP285_Z0 + 2_500;
        e.receive(1, &mp285_frame(Some(b'm'), [MP285_X0, MP285_X0, z]));
        e.receive(0, b"SVO 1 1\nMOV 1 42.5\nERR?\n");
        let start_us = 14 * MP285_BYTE_US;
        e.run_until(t(50_000), usize::MAX);
        assert_eq!(sent(&mut e, 0), b"0\n", "the PI took both commands");
        let mid = e.snapshot().truth;
        assert!((mid.piezo_nm - 42_500.0).abs() < 0.1, "{}", mid.piezo_nm);
        // Both in one snapshot: the piezo has settled while the manipulator is under way.
        let steps = (50_000 - start_us) / 200;
        assert_eq!(mid.manipulator_nm, 3_000_000.0 + steps as f64 * 40.0);
        assert!(sent(&mut e, 1).is_empty());
        // The MP-285 answers CR when the move ends, one byte time later.
        let done_us = start_us + 500_000 + MP285_BYTE_US;
        e.run_until(t(done_us - 1), usize::MAX);
        assert!(sent(&mut e, 1).is_empty());
        e.run_until(t(done_us), usize::MAX);
        assert_eq!(sent(&mut e, 1), b"\r");
        let after = e.snapshot().truth;
        assert_eq!(after.now, t(done_us));
        assert_eq!(after.manipulator_nm, 3_100_000.0);
        assert_eq!((after.steps.executed, after.steps.lost), (2_500, 0));
        assert!(
            (after.piezo_nm - 42_500.0).abs() < 0.1,
            "{}",
            after.piezo_nm
        );
        assert_eq!(sent(&mut e, 0), b"0\n");
    }

    #[test]
    fn faults_on_one_port_do_not_touch_the_other() {
        let lossy = LinkFaults::both(FaultRates {
            drop: 0.05,
            corrupt: 0.05,
            ..FaultRates::NONE
        });
        let mut pi_alone = composite(lossy, &[DeviceKind::PiE709]);
        let mut mp_alone = composite(lossy, &[DeviceKind::Mp285]);
        let mut both = composite(lossy, &[DeviceKind::PiE709, DeviceKind::Mp285]);
        // The same requests at the same times; the composite rig serves both at once.
        for i in 0..20 {
            let at = t(i * 20_000);
            for e in [&mut pi_alone, &mut mp_alone, &mut both] {
                e.run_until(at, usize::MAX);
            }
            pi_alone.receive(0, b"*IDN?\n");
            both.receive(0, b"*IDN?\n");
            mp_alone.receive(0, b"c\r");
            both.receive(1, b"c\r");
        }
        for e in [&mut pi_alone, &mut mp_alone, &mut both] {
            e.run_until(t(500_000), usize::MAX);
        }
        let pi = both.port_link_stats(0).unwrap();
        assert!(pi.to_controller.dropped + pi.to_controller.corrupted > 0);
        assert!(pi.to_host.dropped + pi.to_host.corrupted > 0);
        // The PI's line is the one-device rig's, byte for byte, whatever the MP-285's does:
        // its own injectors, seeded as a one-device rig's.
        assert_eq!(sent(&mut both, 0), sent(&mut pi_alone, 0));
        assert_eq!(Some(pi), pi_alone.port_link_stats(0));
        // The MP-285's line has injectors of its own, seeded apart: another fault pattern
        // on the same bytes than it would have on port 0.
        let mp = both.port_link_stats(1).unwrap();
        let mp_first = mp_alone.port_link_stats(0).unwrap();
        assert_eq!(mp.to_controller.bytes_in, 40);
        assert_eq!(mp_first.to_controller.bytes_in, 40);
        assert_ne!(
            (mp.to_controller, mp.to_host),
            (mp_first.to_controller, mp_first.to_host)
        );
        assert_ne!(sent(&mut both, 1), sent(&mut mp_alone, 0));
    }
}
