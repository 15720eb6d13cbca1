//! The deterministic core of the rig: the real controller on simulated peripherals,
//! the plant, and the faulty link, advanced event by event in controller time.
//!
//! The engine never reads a clock and never touches the pty: the rig thread hands it
//! received bytes and the time to run to, and takes the bytes released toward the host.
//! Between events nothing happens, so it jumps from one event to the next: the
//! controller's `poll_at()`, and the arrival of bytes held back by a fault injector.
//! Each event costs a few calls and no allocation, so tens of thousands of step edges
//! per simulated second run much faster than real time.

use zfocus_firmware::{Controller, Duration, Instant, PiezoHw, StepperHw};
use zfocus_protocol::{Status, WireFrame};

use crate::config::{SeedSource, SimConfig};
use crate::faults::{FaultInjector, FaultStats};
use crate::peripherals::{DriverLine, LimitSwitch, SimPin, SimSensor, SimSpi, SimSwitch};
use crate::plant::{BusFaults, Plant, PlantTruth, SharedPlant};

/// The controller as the simulator builds it.
pub(crate) type SimController =
    Controller<SimSpi, SimSensor, SimPin, SimPin, SimPin, SimSwitch, SimSwitch>;

/// The simulator's stage clock: wall-clock nanoseconds since the first read, wrapping
/// every 4.3 s (the controller takes differences of reads microseconds apart).
fn wall_ns() -> u32 {
    static EPOCH: std::sync::OnceLock<std::time::Instant> = std::sync::OnceLock::new();
    EPOCH
        .get_or_init(std::time::Instant::now)
        .elapsed()
        .as_nanos() as u32
}

/// How many times the controller may ask to be polled again at the same instant before
/// the engine moves it on by a microsecond (a controller bug must not hang the rig).
const MAX_POLLS_PER_INSTANT: u32 = 16;

/// Counters of the simulated link, both directions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct SimLinkStats {
    /// Host -> controller injector.
    pub to_controller: FaultStats,
    /// Controller -> host injector.
    pub to_host: FaultStats,
    /// Frames the controller queued for the host (boot's excluded).
    pub frames_to_host: u64,
    /// Bytes dropped because the host did not read them and the pty was full.
    pub host_overflow_bytes: u64,
    /// Times the controller asked for a poll it had just had, and was moved on.
    pub stalled_polls: u64,
}

/// The simulated rig without its pty and thread.
pub(crate) struct Engine {
    controller: SimController,
    plant: SharedPlant,
    now: Instant,
    to_controller: FaultInjector,
    to_host: FaultInjector,
    /// Scratch for bytes released toward the controller.
    inbound: Vec<u8>,
    /// Bytes released toward the host, not yet written to the pty.
    outbox: Vec<u8>,
    /// While set (during boot), controller frames go here instead of to the host.
    capture: Option<Vec<WireFrame>>,
    stats: SimLinkStats,
    /// Instant polled last, and how often.
    last_poll: Option<(Instant, u32)>,
}

impl Engine {
    /// Builds the plant, the peripherals and the controller at time 0.
    pub(crate) fn new(config: &SimConfig) -> Self {
        let plant = Plant::shared(&config.plant);
        let piezo = PiezoHw {
            spi: SimSpi::new(plant.clone()),
            sensor: SimSensor::new(
                plant.clone(),
                config.plant.sensor_noise_nm_rms,
                config.seed_for(SeedSource::Sensor),
            ),
        };
        let stepper = StepperHw {
            step: SimPin::new(plant.clone(), DriverLine::Step),
            dir: SimPin::new(plant.clone(), DriverLine::Dir),
            enable: SimPin::new(plant.clone(), DriverLine::Enable),
            limit_low: SimSwitch::new(plant.clone(), LimitSwitch::Low),
            limit_high: SimSwitch::new(plant.clone(), LimitSwitch::High),
        };
        let now = Instant::from_micros(0);
        let mut controller = Controller::new(config.controller, piezo, Some(stepper), now);
        // The loop's stage times on the wall clock (`zfocus track --latency`).
        controller.set_stage_clock(Some(wall_ns));
        Engine {
            controller,
            plant,
            now,
            to_controller: FaultInjector::new(
                config.link_faults.to_controller,
                config.seed_for(SeedSource::ToController),
            ),
            to_host: FaultInjector::new(
                config.link_faults.to_host,
                config.seed_for(SeedSource::ToHost),
            ),
            inbound: Vec::with_capacity(256),
            outbox: Vec::with_capacity(1024),
            capture: None,
            stats: SimLinkStats::default(),
            last_poll: None,
        }
    }

    /// Controller time simulated so far.
    pub(crate) fn now(&self) -> Instant {
        self.now
    }

    /// Bytes from the host, sent now: they pass the link's faults on the way in.
    pub(crate) fn receive(&mut self, bytes: &[u8]) {
        self.to_controller.push(bytes, self.now);
        // Bytes that arrive at once are handled at once, without moving time.
        self.run_until(self.now, usize::MAX);
    }

    /// Hands `bytes` to the controller now, bypassing the link (boot's requests).
    pub(crate) fn inject_direct(&mut self, bytes: &[u8]) {
        self.sync_plant(self.now);
        self.controller.handle_bytes(bytes, self.now);
        self.drain_controller();
    }

    /// While capturing, the controller's frames are collected instead of sent.
    pub(crate) fn set_capture(&mut self, on: bool) {
        self.capture = if on { Some(Vec::new()) } else { None };
    }

    /// Frames captured since the last call.
    pub(crate) fn take_captured(&mut self) -> Vec<WireFrame> {
        self.capture
            .as_mut()
            .map(std::mem::take)
            .unwrap_or_default()
    }

    /// The earliest time something happens, if anything is pending.
    pub(crate) fn next_event(&self) -> Option<Instant> {
        self.next_events().0
    }

    /// The earliest event, and the controller's own next poll (asked once: it is the
    /// most expensive call per event).
    fn next_events(&self) -> (Option<Instant>, Option<Instant>) {
        let poll_at = self.controller.poll_at();
        let next = [
            poll_at,
            self.to_controller.next_release(),
            self.to_host.next_release(),
        ]
        .into_iter()
        .flatten()
        .min();
        (next, poll_at)
    }

    /// Runs every event up to `until`, then sets the time to `until`. Stops early, and
    /// returns false, after `budget` events (so the caller can attend to its pty).
    pub(crate) fn run_until(&mut self, until: Instant, budget: usize) -> bool {
        let mut events = 0usize;
        while let (Some(next), poll_at) = self.next_events() {
            let at = self.event_time(next);
            if at > until {
                break;
            }
            if events >= budget {
                return false;
            }
            self.step(at, poll_at.is_some_and(|t| t <= at));
            events += 1;
        }
        if until > self.now {
            self.now = until;
            self.sync_plant(until);
        }
        true
    }

    /// Runs for `by` of controller time (all events, no budget).
    pub(crate) fn run_for(&mut self, by: Duration) {
        let until = self.now + by;
        self.run_until(until, usize::MAX);
    }

    /// When an event due at `next` is run: never before now, and never the same
    /// instant more than [`MAX_POLLS_PER_INSTANT`] times.
    fn event_time(&mut self, next: Instant) -> Instant {
        let at = next.max(self.now);
        match self.last_poll {
            Some((t, n)) if t == at && n >= MAX_POLLS_PER_INSTANT => {
                self.stats.stalled_polls += 1;
                at + Duration::from_micros(1)
            }
            _ => at,
        }
    }

    /// One event at `at`: deliver arrived bytes, poll if due, route the controller's frames.
    /// Work the bytes make due at `at` is polled as the next event, at the same instant.
    fn step(&mut self, at: Instant, poll_due: bool) {
        self.now = at;
        self.sync_plant(at);
        self.inbound.clear();
        if self.to_controller.release_into(at, &mut self.inbound) > 0 {
            self.controller.handle_bytes(&self.inbound, at);
        }
        if poll_due {
            self.last_poll = match self.last_poll {
                Some((t, n)) if t == at => Some((t, n + 1)),
                _ => Some((at, 1)),
            };
            self.controller.poll(at);
        }
        self.drain_controller();
    }

    /// Moves the controller's frames toward the host (or into the capture).
    fn drain_controller(&mut self) {
        while let Some(frame) = self.controller.pop_outbound() {
            match self.capture.as_mut() {
                Some(captured) => captured.push(frame),
                None => {
                    self.stats.frames_to_host += 1;
                    self.to_host.push(&frame, self.now);
                }
            }
        }
        self.to_host.release_into(self.now, &mut self.outbox);
    }

    fn sync_plant(&self, at: Instant) {
        self.plant.borrow_mut().set_now(at);
    }

    /// Bytes waiting to be written to the host.
    pub(crate) fn outbox(&mut self) -> &mut Vec<u8> {
        &mut self.outbox
    }

    /// Whether every byte for the host has been written.
    pub(crate) fn outbox_is_empty(&self) -> bool {
        self.outbox.is_empty()
    }

    /// Counts bytes the host never read.
    pub(crate) fn count_overflow(&mut self, bytes: usize) {
        self.stats.host_overflow_bytes += bytes as u64;
    }

    /// The plant's true state now.
    pub(crate) fn truth(&self) -> PlantTruth {
        self.plant.borrow_mut().truth()
    }

    /// What the controller would answer to `GetStatus` now.
    pub(crate) fn status(&self) -> Status {
        self.sync_plant(self.now);
        self.controller.status(self.now)
    }

    /// What the controller would answer to `GetFocusState` now.
    /// The controller's share of the last two measured frames' way to the piezo.
    pub(crate) fn loop_traces(&self) -> [Option<zfocus_firmware::LoopTrace>; 2] {
        self.controller.loop_traces()
    }

    pub(crate) fn focus_state(&self) -> zfocus_protocol::FocusState {
        self.sync_plant(self.now);
        self.controller.focus_state(self.now)
    }

    /// Link counters.
    pub(crate) fn link_stats(&self) -> SimLinkStats {
        SimLinkStats {
            to_controller: self.to_controller.stats(),
            to_host: self.to_host.stats(),
            ..self.stats
        }
    }

    /// Makes the DAC or sensor bus fail (or recover).
    pub(crate) fn set_bus_faults(&mut self, faults: BusFaults) {
        self.plant.borrow_mut().bus_faults = faults;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::BootState;
    use crate::faults::{FaultRates, LinkFaults};
    use zfocus_protocol::{
        encode, Answer, Axis, Command, FrameDecoder, Request, ToHost, MAX_FRAME_LEN,
    };

    fn fresh(link_faults: LinkFaults) -> Engine {
        Engine::new(&SimConfig {
            boot: BootState::Fresh,
            link_faults,
            ..SimConfig::stepped()
        })
    }

    fn send(engine: &mut Engine, seq: u16, body: Command) {
        engine.receive(&encode(&Request { seq, body }).unwrap());
    }

    fn replies(engine: &mut Engine) -> Vec<ToHost> {
        let bytes = std::mem::take(engine.outbox());
        let mut d = FrameDecoder::<MAX_FRAME_LEN>::new();
        d.feed::<ToHost>(&bytes).filter_map(Result::ok).collect()
    }

    #[test]
    fn a_request_is_answered_at_the_present_time() {
        let mut e = fresh(LinkFaults::NONE);
        e.run_for(Duration::from_millis(3));
        send(&mut e, 7, Command::GetStatus);
        assert_eq!(e.now().as_micros(), 3_000, "receiving does not move time");
        match replies(&mut e).as_slice() {
            [ToHost::Reply(r)] => {
                assert_eq!(r.seq, 7);
                match r.result {
                    Ok(Answer::Status(s)) => assert_eq!(s.now_us, 3_000),
                    other => panic!("{other:?}"),
                }
            }
            other => panic!("{other:?}"),
        }
        assert_eq!(e.link_stats().frames_to_host, 1);
    }

    #[test]
    fn delayed_bytes_arrive_later_in_simulated_time() {
        let delay_all = FaultRates {
            delay: 1.0,
            max_delay_us: 1_000,
            ..FaultRates::NONE
        };
        let mut e = fresh(LinkFaults {
            to_controller: delay_all,
            to_host: FaultRates::NONE,
        });
        send(&mut e, 1, Command::Heartbeat);
        assert!(replies(&mut e).is_empty(), "still on the wire");
        let due = e.next_event().unwrap();
        assert!(due.as_micros() >= 1 && due.as_micros() <= 1_000, "{due}");
        e.run_until(Instant::from_micros(1_000), usize::MAX);
        assert!(matches!(
            replies(&mut e).as_slice(),
            [ToHost::Reply(r)] if r.seq == 1 && r.result == Ok(Answer::Ack)
        ));
    }

    #[test]
    fn same_seed_same_run_at_the_engine_level() {
        let run = || {
            let mut e = fresh(LinkFaults::both(FaultRates {
                corrupt: 0.02,
                ..FaultRates::NONE
            }));
            for seq in 0..50u16 {
                send(
                    &mut e,
                    seq,
                    Command::MoveTo {
                        axis: Axis::Piezo,
                        position_nm: i32::from(seq) * 1_000,
                    },
                );
                e.run_for(Duration::from_millis(2));
            }
            (e.truth(), std::mem::take(e.outbox()), e.link_stats())
        };
        let (a, out_a, stats_a) = run();
        let (b, out_b, stats_b) = run();
        assert_eq!(a, b);
        assert_eq!(out_a, out_b);
        assert_eq!(stats_a, stats_b);
        assert!(
            stats_a.to_host.corrupted > 0 && a.dac_writes > 100,
            "{stats_a:?} {a:?}"
        );
    }

    #[test]
    fn budget_bounds_the_events_of_one_call() {
        let mut e = fresh(LinkFaults::NONE);
        send(
            &mut e,
            1,
            Command::MoveTo {
                axis: Axis::Piezo,
                position_nm: 90_000,
            },
        );
        // 90 um at 1 mm/s is 900 setpoint updates of 100 us: 10 events are not enough.
        assert!(!e.run_until(Instant::from_micros(100_000), 10));
        assert!(e.now() < Instant::from_micros(100_000));
        assert!(e.run_until(Instant::from_micros(100_000), usize::MAX));
        assert_eq!(e.now().as_micros(), 100_000);
    }
}
