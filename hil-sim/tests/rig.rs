//! End-to-end checks of the simulated rig through its real pseudo-terminal.

use std::io::{Read, Write};
use std::time::{Duration as WallDuration, Instant as WallInstant};

use serialport::SerialPort;
use zfocus_firmware::Duration;
use zfocus_hil_sim::{BootState, ClockMode, FaultRates, LinkFaults, SimConfig, SimRig};
use zfocus_protocol::{
    encode, Answer, Axis, Command, ErrorCode, Event, FrameDecoder, Reply, Request, ToHost,
    MAX_FRAME_LEN,
};

/// A minimal host: sends requests, collects replies and events.
struct Host {
    port: Box<dyn SerialPort>,
    decoder: FrameDecoder<MAX_FRAME_LEN>,
    seq: u16,
    events: Vec<Event>,
}

impl Host {
    fn open(rig: &SimRig) -> Host {
        let port = serialport::new(rig.port_path(), 115_200)
            .timeout(WallDuration::from_millis(5))
            .open()
            .expect("open the rig's pty by path");
        Host {
            port,
            decoder: FrameDecoder::new(),
            seq: 0,
            events: Vec::new(),
        }
    }

    fn send(&mut self, body: Command) -> u16 {
        self.seq = self.seq.wrapping_add(1);
        let frame = encode(&Request {
            seq: self.seq,
            body,
        })
        .unwrap();
        self.port.write_all(&frame).unwrap();
        self.seq
    }

    /// Reads until the reply to `seq` arrives (events are kept), or `timeout` passes.
    fn reply(&mut self, seq: u16, timeout: WallDuration) -> Option<Reply> {
        let deadline = WallInstant::now() + timeout;
        let mut buf = [0u8; 256];
        while WallInstant::now() < deadline {
            let n = match self.port.read(&mut buf) {
                Ok(n) => n,
                Err(e) if e.kind() == std::io::ErrorKind::TimedOut => continue,
                Err(e) => panic!("host read failed: {e}"),
            };
            let mut found = None;
            for msg in self.decoder.feed::<ToHost>(&buf[..n]) {
                match msg {
                    Ok(ToHost::Reply(r)) if r.seq == seq => found = Some(r),
                    Ok(ToHost::Event(e)) => self.events.push(e),
                    _ => {}
                }
            }
            if found.is_some() {
                return found;
            }
        }
        None
    }

    fn call(&mut self, body: Command) -> Result<Answer, ErrorCode> {
        let seq = self.send(body);
        self.reply(seq, WallDuration::from_secs(2))
            .expect("a reply within 2 s")
            .result
    }
}

fn stepped(boot: BootState) -> SimConfig {
    SimConfig {
        clock: ClockMode::Stepped,
        boot,
        ..SimConfig::default()
    }
}

#[test]
fn get_status_over_the_pty() {
    let rig = SimRig::spawn(stepped(BootState::Fresh)).unwrap();
    assert!(rig.port_path().starts_with("/dev/"));
    let mut host = Host::open(&rig);
    let status = match host.call(Command::GetStatus) {
        Ok(Answer::Status(s)) => s,
        other => panic!("expected a status, got {other:?}"),
    };
    let manip = status.axes[Axis::Manipulator.index()].unwrap();
    assert!(!manip.homed, "fresh boot leaves the manipulator unhomed");
    let piezo = status.axes[Axis::Piezo.index()].unwrap();
    assert!(piezo.position_nm.abs() <= 3, "{piezo:?}");
    // Request/reply works without time moving on the stepped clock.
    assert_eq!(status.now_us, 0);
    assert_eq!(rig.now().as_micros(), 0);
    // Unhomed stepper refuses moves.
    assert_eq!(
        host.call(Command::MoveBy {
            axis: Axis::Manipulator,
            delta_nm: 1_000
        }),
        Err(ErrorCode::NotHomed)
    );
}

#[test]
fn a_host_can_close_and_reopen_the_port() {
    let rig = SimRig::spawn(stepped(BootState::Fresh)).unwrap();
    for _ in 0..3 {
        let mut host = Host::open(&rig);
        assert_eq!(host.call(Command::Heartbeat), Ok(Answer::Ack));
    }
}

#[test]
fn piezo_move_to_50_um_settles_within_5_nm() {
    let rig = SimRig::spawn(stepped(BootState::Fresh)).unwrap();
    let mut host = Host::open(&rig);
    assert_eq!(
        host.call(Command::SetSpeed {
            axis: Axis::Piezo,
            nm_per_s: 10_000_000
        }),
        Ok(Answer::Ack)
    );
    assert_eq!(
        host.call(Command::MoveTo {
            axis: Axis::Piezo,
            position_nm: 50_000
        }),
        Ok(Answer::Ack)
    );
    rig.advance(Duration::from_millis(20));
    let truth = rig.truth();
    assert_eq!(truth.now.as_micros(), 20_000);
    assert!(
        (truth.piezo_nm - 50_000.0).abs() < 5.0,
        "piezo at {} nm",
        truth.piezo_nm
    );
    // The code is the nearest DAC step to 50 um.
    assert_eq!(truth.piezo_dac_code, 524_288);
    let status = match host.call(Command::GetStatus) {
        Ok(Answer::Status(s)) => s,
        other => panic!("{other:?}"),
    };
    let piezo = status.axes[Axis::Piezo.index()].unwrap();
    assert!((piezo.position_nm - 50_000).abs() <= 5, "{piezo:?}");
    assert!(!piezo.moving);
    // The settle event reached the host.
    host.call(Command::Heartbeat).unwrap();
    assert!(
        host.events.iter().any(|e| matches!(
            e,
            Event::MoveDone {
                axis: Axis::Piezo,
                ..
            }
        )),
        "{:?}",
        host.events
    );
}

#[test]
fn homed_at_mid_boot_parks_the_manipulator_at_12_5_mm() {
    let rig = SimRig::spawn(stepped(BootState::HomedAtMid)).unwrap();
    let truth = rig.truth();
    assert!(
        (truth.manipulator_nm - 12_500_000.0).abs() < 1.0,
        "manipulator at {} nm",
        truth.manipulator_nm
    );
    assert_eq!(truth.steps.overspeed, 0);
    assert_eq!(truth.steps.lost, 0);
    // Homing from 3 mm and parking at mid-travel take seconds of simulated time
    // (the wall time it costs is reported by `cargo bench --bench rig`).
    assert!(truth.now.as_micros() > 5_000_000, "{truth:?}");
    let mut host = Host::open(&rig);
    let status = match host.call(Command::GetStatus) {
        Ok(Answer::Status(s)) => s,
        other => panic!("{other:?}"),
    };
    let manip = status.axes[Axis::Manipulator.index()].unwrap();
    assert!(manip.homed && !manip.moving);
    assert_eq!(manip.position_nm, 12_500_000);
    assert_eq!(manip.fault, None);
    // Boot's replies never reach the host: the first frame it reads is its own reply.
    assert!(host.events.is_empty(), "{:?}", host.events);
}

#[test]
fn stepped_runs_are_deterministic_for_a_seed() {
    let run = |seed: u64| {
        let rig = SimRig::spawn(SimConfig {
            seed,
            ..stepped(BootState::Fresh)
        })
        .unwrap();
        let mut host = Host::open(&rig);
        host.call(Command::Home {
            axis: Axis::Manipulator,
        })
        .unwrap();
        for _ in 0..4 {
            rig.advance(Duration::from_millis(500));
            host.call(Command::Heartbeat).unwrap();
        }
        host.call(Command::MoveTo {
            axis: Axis::Piezo,
            position_nm: 12_345,
        })
        .unwrap();
        rig.advance(Duration::from_millis(3));
        let status = match host.call(Command::GetStatus) {
            Ok(Answer::Status(s)) => s,
            other => panic!("{other:?}"),
        };
        (
            rig.truth(),
            status.axes[Axis::Piezo.index()].unwrap().position_nm,
        )
    };
    let (a, sa) = run(5);
    let (b, sb) = run(5);
    assert_eq!(a, b);
    assert_eq!(sa, sb, "same sensor noise for the same seed");
    assert!(a.steps.executed > 40_000, "{a:?}");
    assert_eq!(a.now.as_micros(), 2_003_000);
}

#[test]
fn corrupted_link_still_answers_and_counts_faults() {
    let rig = SimRig::spawn(SimConfig {
        seed: 9,
        link_faults: LinkFaults::both(FaultRates {
            corrupt: 0.01,
            ..FaultRates::NONE
        }),
        ..stepped(BootState::Fresh)
    })
    .unwrap();
    let mut host = Host::open(&rig);
    // Heartbeat frames are ~10 bytes each way: about 0.99^20 = 82% get through whole.
    let mut answered = 0;
    for _ in 0..200 {
        let seq = host.send(Command::Heartbeat);
        if let Some(reply) = host.reply(seq, WallDuration::from_millis(10)) {
            assert_eq!(reply.result, Ok(Answer::Ack));
            answered += 1;
        }
    }
    let link = rig.link_stats().unwrap();
    assert!(link.to_controller.corrupted > 0, "{link:?}");
    assert!(link.to_host.corrupted > 0, "{link:?}");
    // Corrupted frames go unanswered (CRC), never answered wrongly.
    assert!((130..200).contains(&answered), "{answered} of 200");
}

#[test]
fn real_time_rig_follows_the_wall_clock() {
    let rig = SimRig::spawn(SimConfig {
        boot: BootState::Fresh,
        ..SimConfig::default()
    })
    .unwrap();
    let t0 = rig.now();
    let mut host = Host::open(&rig);
    host.call(Command::MoveTo {
        axis: Axis::Piezo,
        position_nm: 1_000,
    })
    .unwrap();
    std::thread::sleep(WallDuration::from_millis(50));
    let truth = rig.truth();
    assert!((truth.now - t0).as_micros() >= 50_000);
    assert!((truth.piezo_nm - 1_000.0).abs() < 5.0, "{truth:?}");
    rig.shutdown();
}

#[test]
fn full_speed_manipulator_move_never_outruns_the_motor() {
    let rig = SimRig::spawn(stepped(BootState::HomedAtMid)).unwrap();
    let mut host = Host::open(&rig);
    let before = rig.truth();
    assert_eq!(
        host.call(Command::SetSpeed {
            axis: Axis::Manipulator,
            nm_per_s: 2_900_000
        }),
        Ok(Answer::Ack)
    );
    assert_eq!(
        host.call(Command::MoveBy {
            axis: Axis::Manipulator,
            delta_nm: -1_000_000
        }),
        Ok(Answer::Ack)
    );
    // Profile: v^2/a = 0.42 mm < 1 mm, so t = d/v + v/a = 0.345 s + 0.145 s = 0.49 s.
    for _ in 0..4 {
        rig.advance(Duration::from_millis(150));
        host.call(Command::Heartbeat).unwrap();
    }
    let truth = rig.truth();
    assert_eq!(truth.manipulator_nm, 11_500_000.0);
    assert_eq!(truth.steps.executed - before.steps.executed, 25_000);
    assert_eq!(truth.steps.overspeed, 0, "{:?}", truth.steps);
    assert!(truth.steps.min_interval_us.is_some_and(|us| us >= 13));
    host.call(Command::Heartbeat).unwrap();
    assert!(host.events.iter().any(|e| matches!(
        e,
        Event::MoveDone {
            axis: Axis::Manipulator,
            position_nm: 11_500_000
        }
    )));
}

#[test]
fn silent_host_mid_move_trips_the_watchdog() {
    let rig = SimRig::spawn(stepped(BootState::HomedAtMid)).unwrap();
    let mut host = Host::open(&rig);
    host.call(Command::MoveBy {
        axis: Axis::Manipulator,
        delta_nm: 5_000_000,
    })
    .unwrap();
    let start = rig.truth();
    rig.advance(Duration::from_millis(1_500));
    let stopped = rig.truth();
    rig.advance(Duration::from_millis(500));
    let later = rig.truth();
    // Stopped after ~1 s of silence at 2 mm/s: well short of the 5 mm asked for.
    let moved = stopped.manipulator_nm - start.manipulator_nm;
    assert!(
        moved > 1_000_000.0 && moved < 2_500_000.0,
        "moved {moved} nm"
    );
    assert_eq!(later.manipulator_nm, stopped.manipulator_nm);
    host.call(Command::Heartbeat).unwrap();
    assert!(
        host.events
            .iter()
            .any(|e| matches!(e, Event::WatchdogStop { .. })),
        "{:?}",
        host.events
    );
}

#[test]
fn injected_dac_bus_failure_latches_a_hardware_fault() {
    let rig = SimRig::spawn(stepped(BootState::Fresh)).unwrap();
    let mut host = Host::open(&rig);
    rig.set_bus_faults(zfocus_hil_sim::BusFaults {
        dac: true,
        sensor: false,
    })
    .unwrap();
    // The move's first step is written with the command (issue 23), so the failed
    // write is the command's answer.
    assert_eq!(
        host.call(Command::MoveTo {
            axis: Axis::Piezo,
            position_nm: 10_000,
        }),
        Err(ErrorCode::Hardware)
    );
    rig.advance(Duration::from_millis(5));
    let truth = rig.truth();
    assert!(truth.spi_errors >= 1, "{truth:?}");
    assert!(truth.piezo_nm.abs() < 1.0, "the piezo did not move");
    let status = rig.controller_status().unwrap();
    assert_eq!(
        status.axes[Axis::Piezo.index()].unwrap().fault,
        Some(zfocus_protocol::Fault::Hardware)
    );
}
