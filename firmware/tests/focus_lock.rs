//! The controller's depth fusion and focus lock in closed loop (issue 5, issue 16): the
//! controller on the test bench with a camera model (an object, noise, latency) feeding
//! it measurements, as the host would. Needs the crate's `test-support` feature (on for
//! this crate's own tests, through its dev-dependency on itself).

use zfocus_firmware::test_support::{move_to, Gauss, Rig, TestController};
use zfocus_firmware::{default_filter_tuning, default_lock_tuning, ControllerConfig, DAC_MAX_CODE};
use zfocus_protocol::{
    encode, Answer, Axis, AxisSelect, Command, ErrorCode, Event, Fault, FilterTuning, FocusState,
    LockPhase, LostReason, MeasurementKind, Rejection, Request, ToHost,
};

// ---- Depth fusion and focus lock (issue 5) ----

fn absolute(frame_time_us: u64, value_nm: i32) -> Command {
    Command::Measurement {
        frame_time_us,
        kind: MeasurementKind::Absolute,
        value_nm,
        variance_nm2: 2_500.0,
    }
}

/// The rig, a camera and an object: the object's own position relative to the focal
/// plane (stage excluded) is `object_nm(t)`; the camera sees `object + piezo` with noise.
struct Plant {
    r: Rig,
    seq: u16,
    noise: Gauss,
    sigma_nm: f64,
    object_nm: fn(f64) -> f64,
    /// Exposure-to-arrival latency of a frame, us.
    latency_us: u64,
}

impl Plant {
    fn new(object_nm: fn(f64) -> f64) -> Self {
        let mut r = Rig::homed();
        // Park the piezo mid-range, then start.
        assert_eq!(r.send(0, move_to(Axis::Piezo, 50_000)), Ok(Answer::Ack));
        // Up to just before the first frame (1 s) of every test.
        r.run_to(990_000);
        Plant {
            r,
            seq: 1,
            noise: Gauss(0x9E37_79B9_7F4A_7C15),
            sigma_nm: 50.0,
            object_nm,
            latency_us: 3_000,
        }
    }

    fn send(&mut self, body: Command) -> Result<Answer, ErrorCode> {
        self.seq = self.seq.wrapping_add(1);
        self.r.send(self.seq, body)
    }

    /// Where the piezo physically is: the last DAC code, in nm.
    fn piezo_nm(&self) -> f64 {
        let code = *self.r.b.borrow().codes.last().unwrap();
        f64::from(code) * 100_000.0 / f64::from(DAC_MAX_CODE)
    }

    fn true_defocus_nm(&self, t_us: u64) -> f64 {
        (self.object_nm)(t_us as f64 * 1e-6) + self.piezo_nm()
    }

    /// Exposes a frame at `t_us`, delivers its measurement `latency_us` later; returns the
    /// true defocus at exposure and the controller's answer.
    fn frame(&mut self, t_us: u64) -> (f64, Result<Answer, ErrorCode>) {
        self.r.run_to(t_us);
        let truth = self.true_defocus_nm(t_us);
        let measured = truth + self.sigma_nm * self.noise.next();
        self.r.run_to(t_us + self.latency_us);
        (truth, self.send(absolute(t_us, measured.round() as i32)))
    }

    fn state(&mut self) -> FocusState {
        match self.send(Command::GetFocusState) {
            Ok(Answer::FocusState(s)) => s,
            other => panic!("{other:?}"),
        }
    }
}

/// 2 um out of focus at the first frame (1 s), drifting 1 um/s plus a 0.5 um, 0.2 Hz sine.
fn drifting_sine(t_s: f64) -> f64 {
    let t = t_s - 1.0;
    2_000.0 - 50_000.0 + 1_000.0 * t + 500.0 * (2.0 * std::f64::consts::PI * 0.2 * t).sin()
}

#[test]
fn focus_lock_holds_a_drifting_sine_object() {
    let mut p = Plant::new(drifting_sine);
    let t0 = 1_000_000u64;
    assert!((p.true_defocus_nm(t0) - 2_000.0).abs() < 1.0);
    // Issue 5's filter (q = 1e6, no manoeuvre compensation), as this test was tuned: the
    // issue-16 default follows turns faster, and its rate estimate is noisier at 50 nm.
    assert_eq!(
        p.send(Command::SetFilterTuning(FilterTuning {
            process_noise_nm2_per_s3: 1.0e6,
            manoeuvre_noise_factor: 1.0,
            reacquire_after: 0,
            ..default_filter_tuning()
        })),
        Ok(Answer::Ack)
    );
    assert_eq!(
        p.send(Command::FocusLock {
            enable: true,
            target_defocus_nm: 0
        }),
        Ok(Answer::Ack)
    );
    let mut residuals = Vec::new();
    let mut locked_at_frame = None;
    for k in 0..1_000u64 {
        let (truth, answer) = p.frame(t0 + 10_000 * k);
        assert_eq!(answer, Ok(Answer::Ack), "frame {k}");
        if locked_at_frame.is_none()
            && p.r
                .events()
                .iter()
                .any(|e| matches!(e, Event::FocusLocked { .. }))
        {
            locked_at_frame = Some(k);
        }
        if k >= 50 {
            residuals.push(truth);
        }
    }
    let rms = (residuals.iter().map(|r| r * r).sum::<f64>() / residuals.len() as f64).sqrt();
    let worst = residuals.iter().fold(0.0f64, |m, r| m.max(r.abs()));
    println!(
        "focus lock, 1 um/s + 0.5 um 0.2 Hz sine, 100 frames/s, sigma 50 nm, 3 ms latency: \
         locked at frame {locked_at_frame:?} (from 2 um off), residual defocus RMS {rms:.1} nm, \
         worst {worst:.1} nm over {} frames",
        residuals.len()
    );
    let locked_at_frame = locked_at_frame.expect("locked");
    assert!(locked_at_frame < 10, "locked at frame {locked_at_frame}");
    // Issue 5's target is 50 nm; the generous bound leaves room for retuning.
    assert!(rms < 60.0, "residual RMS {rms} nm");
    let s = p.state();
    assert_eq!(s.lock, LockPhase::Locked);
    assert_eq!((s.accepted, s.outliers, s.invalid), (1_000, 0, 0));
    // The filter learned the object's own rate: 1 um/s plus the sine's 0.63 um/s swing.
    assert!(
        (s.rate_nm_per_s - 1_000.0).abs() < 700.0,
        "rate {}",
        s.rate_nm_per_s
    );
    // No loss, and no MoveDone flood from the 1000 corrections (only the parking move's).
    let after_engage: Vec<&ToHost> =
        p.r.log
            .iter()
            .filter(|(t, _)| *t >= t0)
            .map(|(_, m)| m)
            .collect();
    assert!(!after_engage.iter().any(|m| matches!(
        m,
        ToHost::Event(Event::FocusLost { .. } | Event::MoveDone { .. })
    )));
}

#[test]
fn lock_acquires_within_ten_frames_from_two_um_off() {
    // A static object 2 um beyond focus.
    let mut p = Plant::new(|_| 2_000.0 - 50_000.0);
    assert_eq!(
        p.send(Command::FocusLock {
            enable: true,
            target_defocus_nm: 0
        }),
        Ok(Answer::Ack)
    );
    let t0 = 1_000_000u64;
    let mut frames = 0;
    while !p
        .r
        .events()
        .iter()
        .any(|e| matches!(e, Event::FocusLocked { .. }))
    {
        assert!(frames < 10, "not locked after 10 frames");
        assert_eq!(p.frame(t0 + 10_000 * frames).1, Ok(Answer::Ack));
        frames += 1;
    }
    let defocus = p.true_defocus_nm(t0 + 10_000 * frames);
    println!("locked after {frames} frames from 2 um off; defocus then {defocus:.1} nm");
    assert!(defocus.abs() < 100.0, "defocus {defocus}");
}

#[test]
fn host_silence_loses_the_lock_and_the_piezo_holds() {
    let mut p = Plant::new(|_| 1_000.0 - 50_000.0);
    p.send(Command::FocusLock {
        enable: true,
        target_defocus_nm: 0,
    })
    .unwrap();
    let t0 = 1_000_000u64;
    for k in 0..20 {
        assert_eq!(p.frame(t0 + 10_000 * k).1, Ok(Answer::Ack));
    }
    assert_eq!(p.state().lock, LockPhase::Locked);
    // The host dies: nothing more arrives, not even heartbeats.
    let last_us = p.r.now_us;
    p.r.run_to(last_us + 200_000);
    let codes_before = p.r.dac_writes();
    let held = p.piezo_nm();
    p.r.run_to(last_us + 10_000_000);
    let lost: Vec<Event> =
        p.r.events()
            .into_iter()
            .filter(|e| matches!(e, Event::FocusLost { .. }))
            .collect();
    assert_eq!(lost.len(), 1, "{lost:?}");
    let Event::FocusLost {
        at_us,
        reason,
        piezo_nm,
    } = lost[0]
    else {
        unreachable!()
    };
    assert_eq!(reason, LostReason::Timeout);
    // 250 ms after the last fused measurement (which arrived at `last_us`).
    assert_eq!(at_us, last_us + 250_001);
    assert!((f64::from(piezo_nm) - held).abs() < 1.0);
    // No motion at all: no DAC write since before the loss, no watchdog stop, no fault.
    assert_eq!(p.r.dac_writes(), codes_before);
    assert_eq!(p.piezo_nm(), held);
    assert!(!p
        .r
        .events()
        .iter()
        .any(|e| matches!(e, Event::WatchdogStop { .. })));
    assert!(p.r.c.status(p.r.now()).faults.is_empty());
    let s = p.state();
    assert_eq!(
        (s.lock, s.lost_reason),
        (LockPhase::Lost, Some(LostReason::Timeout))
    );
    assert_eq!(s.filter_time_us, None, "the stale estimate was dropped");
    // Still engaged: host piezo moves stay refused.
    assert_eq!(p.send(move_to(Axis::Piezo, 10_000)), Err(ErrorCode::Busy));
    // The host comes back: re-acquired and locked again.
    let t1 = last_us + 10_000_000;
    for k in 0..10 {
        assert_eq!(p.frame(t1 + 10_000 * k).1, Ok(Answer::Ack));
    }
    assert_eq!(p.state().lock, LockPhase::Locked);
    assert_eq!(
        p.r.events()
            .iter()
            .filter(|e| matches!(e, Event::FocusLocked { .. }))
            .count(),
        2
    );
}

#[test]
fn watchdog_stops_an_active_lock_when_it_times_out_first() {
    let mut cfg = ControllerConfig::default_rig();
    cfg.stepper.needs_homing = false;
    cfg.lock.lost_timeout_us = 5_000_000;
    let mut r = Rig::new(cfg);
    assert_eq!(r.send(1, move_to(Axis::Piezo, 50_000)), Ok(Answer::Ack));
    r.run_to(100_000);
    r.send(
        2,
        Command::FocusLock {
            enable: true,
            target_defocus_nm: 0,
        },
    )
    .unwrap();
    r.run_to(110_000);
    assert_eq!(r.send(3, absolute(105_000, 400)), Ok(Answer::Ack));
    r.run_to(3_000_000);
    let events = r.events();
    assert!(
        events.contains(&Event::WatchdogStop { at_us: 1_110_001 }),
        "{events:?}"
    );
    let held = r.axis(Axis::Piezo).target_nm;
    // kp 1.2 of the 400 nm error, and 8 nm of integral: 50 um - 488 nm.
    assert_eq!(held, 49_512);
    assert!(events.contains(&Event::FocusLost {
        at_us: 1_110_001,
        reason: LostReason::Watchdog,
        piezo_nm: held
    }));
    assert!(r.c.status(r.now()).faults.contains(Fault::Watchdog));
    // Measurements alone cannot restart the lock on a faulted piezo.
    assert_eq!(r.send(4, absolute(2_990_000, 0)), Ok(Answer::Ack));
    assert_eq!(r.c.focus_lock().phase().0, LockPhase::Lost);
    assert_eq!(r.axis(Axis::Piezo).target_nm, held);
}

#[test]
fn outliers_in_a_row_lose_the_lock() {
    let mut p = Plant::new(|_| -50_000.0);
    p.send(Command::FocusLock {
        enable: true,
        target_defocus_nm: 0,
    })
    .unwrap();
    let t0 = 1_000_000u64;
    for k in 0..20 {
        assert_eq!(p.frame(t0 + 10_000 * k).1, Ok(Answer::Ack));
    }
    for k in 20..30u64 {
        let t = t0 + 10_000 * k;
        p.r.run_to(t + 3_000);
        // Scattered on both sides: a run of one sign would be a re-acquisition (issue 16).
        let value_nm = if k % 2 == 0 { 30_000 } else { -30_000 };
        assert_eq!(
            p.send(absolute(t, value_nm)),
            Err(ErrorCode::MeasurementRejected(Rejection::Outlier))
        );
    }
    let s = p.state();
    assert_eq!(
        (s.lock, s.lost_reason),
        (LockPhase::Lost, Some(LostReason::Outliers))
    );
    assert_eq!(s.outliers, 10);
}

#[test]
fn retransmitted_measurement_is_fused_once() {
    let mut r = Rig::homed();
    r.run_to(20_000);
    let frame = encode(&Request {
        seq: 7,
        body: absolute(10_000, 1_500),
    })
    .unwrap();
    r.c.handle_bytes(&frame, r.now());
    let first = r.c.pop_outbound().unwrap();
    r.c.handle_bytes(&frame, r.now());
    assert_eq!(r.c.pop_outbound(), Some(first));
    assert_eq!(r.c.fusion().filter().stats().accepted, 1);
    assert_eq!(r.c.status(r.now()).link.retransmissions, 1);
}

#[test]
fn measurement_errors_and_tuning_are_typed() {
    let mut r = Rig::homed();
    r.run_to(20_000);
    let rejected = |why| Err(ErrorCode::MeasurementRejected(why));
    assert_eq!(
        r.send(1, absolute(30_000, 0)),
        rejected(Rejection::InFuture)
    );
    let nan = Command::Measurement {
        frame_time_us: 10_000,
        kind: MeasurementKind::Absolute,
        value_nm: 0,
        variance_nm2: f32::NAN,
    };
    assert_eq!(r.send(2, nan), rejected(Rejection::NotFinite));
    let mut bad = default_filter_tuning();
    bad.gate_sigma = -1.0;
    assert_eq!(
        r.send(3, Command::SetFilterTuning(bad)),
        Err(ErrorCode::InvalidTuning {
            field: zfocus_protocol::TuningField::GateSigma
        })
    );
    let mut lock = default_lock_tuning();
    lock.kp = 2.0;
    assert_eq!(
        r.send(4, Command::SetLockTuning(lock)),
        Err(ErrorCode::InvalidTuning {
            field: zfocus_protocol::TuningField::Kp
        })
    );
    assert_eq!(r.send(5, absolute(10_000, 700)), Ok(Answer::Ack));
    let Ok(Answer::FocusState(s)) = r.send(6, Command::GetFocusState) else {
        panic!()
    };
    assert_eq!((s.filter_time_us, s.defocus_nm), (Some(10_000), 700.0));
    assert_eq!((s.accepted, s.invalid, s.lock), (1, 2, LockPhase::Idle));
    // Retuning resets the filter but keeps the counters.
    assert_eq!(
        r.send(7, Command::SetFilterTuning(default_filter_tuning())),
        Ok(Answer::Ack)
    );
    assert_eq!(r.c.focus_state(r.now()).filter_time_us, None);
    assert_eq!(r.c.focus_state(r.now()).accepted, 1);
    // Engaged: host piezo moves are Busy; Stop releases the lock.
    r.send(
        8,
        Command::FocusLock {
            enable: true,
            target_defocus_nm: 0,
        },
    )
    .unwrap();
    assert_eq!(r.send(9, move_to(Axis::Piezo, 1_000)), Err(ErrorCode::Busy));
    assert_eq!(
        r.send(
            10,
            Command::Stop {
                axis: AxisSelect::All
            }
        ),
        Ok(Answer::Ack)
    );
    assert_eq!(r.send(11, move_to(Axis::Piezo, 1_000)), Ok(Answer::Ack));
}

#[test]
fn controller_ram_is_under_8_kib() {
    let size = core::mem::size_of::<TestController>();
    println!("size_of::<Controller<..test hardware..>>() = {size} B");
    assert!(size < 8 * 1024, "{size} B");
}
