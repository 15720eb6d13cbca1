//! Issue 24: the firmware image itself (the NUCLEO board binary built with `--features
//! qemu`, for Cortex-M4F) under QEMU's netduinoplus2, started by `firmware/board/qemu.sh`
//! and driven over its pty by the unmodified host: the CLI, the link, raw frames.
//!
//! Ignored by default (it needs qemu-system-arm and the image); `.ci/run` installs QEMU,
//! builds the image and runs it:
//!
//! ```sh
//! (cd firmware/board && cargo build --release --features qemu --target-dir target/qemu)
//! ZFOCUS_QEMU_ELF=firmware/board/target/qemu/thumbv7em-none-eabihf/release/zfocus-board-nucleo-f446 \
//!     cargo test -p zfocus --test host qemu:: -- --ignored --test-threads 1
//! ```
//!
//! QEMU runs in real time (no `-icount`), so these waits are wall-clock ones.

use std::io::{BufRead as _, BufReader, Read as _, Write as _};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::Value;
use zfocus_protocol::{
    encode, Answer, Axis, Command as Wire, Event, FrameDecoder, Reply, Request, ToHost,
    MAX_FRAME_LEN,
};

use crate::support::{one_json_object, zfocus};

/// The runner with the image, and the pty it printed; stopped (SIGTERM to its PID) on drop.
struct Qemu {
    runner: Child,
    port: String,
}

impl Qemu {
    fn start() -> Qemu {
        let elf = std::env::var("ZFOCUS_QEMU_ELF").unwrap_or_else(|_| {
            panic!("set ZFOCUS_QEMU_ELF to the qemu image (see this file's doc; .ci/run builds it)")
        });
        let script =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../firmware/board/qemu.sh");
        let mut runner = Command::new("bash")
            .arg(script)
            .args(["--elf", &elf])
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("bash firmware/board/qemu.sh");
        let mut line = String::new();
        BufReader::new(runner.stdout.take().expect("stdout"))
            .read_line(&mut line)
            .expect("the runner's first line");
        let port = line
            .strip_prefix("port: ")
            .unwrap_or_else(|| panic!("expected `port: PATH`, got {line:?}"))
            .trim()
            .to_owned();
        Qemu { runner, port }
    }

    fn stage(&self, args: &[&str]) -> (Option<i32>, Value) {
        let mut all = vec!["stage", "--port", &self.port, "--json"];
        all.extend_from_slice(args);
        let o = zfocus(&all);
        (o.status.code(), one_json_object(&o))
    }
}

impl Drop for Qemu {
    fn drop(&mut self) {
        let _ = nix::sys::signal::kill(
            nix::unistd::Pid::from_raw(self.runner.id() as i32),
            nix::sys::signal::Signal::SIGTERM,
        );
        let _ = self.runner.wait();
    }
}

/// Raw frames over the pty: requests out, replies and events in.
struct Raw {
    port: Box<dyn serialport::SerialPort>,
    decoder: FrameDecoder<MAX_FRAME_LEN>,
    events: Vec<Event>,
}

impl Raw {
    fn open(path: &str) -> Raw {
        let port = serialport::new(path, 115_200)
            .timeout(Duration::from_millis(5))
            .open()
            .expect("open the image's pty");
        Raw {
            port,
            decoder: FrameDecoder::new(),
            events: Vec::new(),
        }
    }

    fn frame(seq: u16, body: Wire) -> Vec<u8> {
        encode(&Request { seq, body }).expect("encode").to_vec()
    }

    fn reply(&mut self, seq: u16) -> Reply {
        let deadline = Instant::now() + Duration::from_secs(2);
        let mut buf = [0u8; 256];
        while Instant::now() < deadline {
            let n = match self.port.read(&mut buf) {
                Ok(n) => n,
                Err(e) if e.kind() == std::io::ErrorKind::TimedOut => continue,
                Err(e) => panic!("read: {e}"),
            };
            let mut found = None;
            for msg in self.decoder.feed::<ToHost>(&buf[..n]) {
                match msg {
                    Ok(ToHost::Reply(r)) if r.seq == seq => found = Some(r),
                    Ok(ToHost::Event(e)) => self.events.push(e),
                    _ => {}
                }
            }
            if let Some(r) = found {
                return r;
            }
        }
        panic!("no reply to seq {seq} within 2 s");
    }

    fn call(&mut self, seq: u16, body: Wire) -> Reply {
        self.port.write_all(&Raw::frame(seq, body)).expect("write");
        self.reply(seq)
    }

    fn piezo_nm(&mut self, seq: u16) -> i64 {
        match self.call(seq, Wire::GetStatus).result {
            Ok(Answer::Status(s)) => {
                i64::from(s.axes[Axis::Piezo.index()].expect("piezo").position_nm)
            }
            other => panic!("{other:?}"),
        }
    }
}

fn um(v: &Value, axis: &str, field: &str) -> f64 {
    v["axes"]
        .as_array()
        .and_then(|a| a.iter().find(|x| x["axis"] == axis))
        .and_then(|x| x[field].as_f64())
        .unwrap_or_else(|| panic!("no {axis}.{field} in {v}"))
}

#[test]
#[ignore = "needs qemu-system-arm and the qemu image (ZFOCUS_QEMU_ELF); run by .ci/run"]
fn the_firmware_image_under_qemu_answers_the_unmodified_host() {
    let q = Qemu::start();

    // info and status, as on the simulated rig.
    let (code, info) = q.stage(&["info"]);
    assert_eq!(code, Some(0), "{info}");
    assert_eq!(info["axes"].as_array().map(Vec::len), Some(2), "{info}");
    assert_eq!(info["watchdog_timeout_s"], 1.0, "{info}");
    let (code, status) = q.stage(&["status"]);
    assert_eq!(code, Some(0), "{status}");

    // A piezo move settles where it was sent; the DAC's codes are what the sensor reads.
    let t = Instant::now();
    let (code, v) = q.stage(&["move", "--axis", "piezo", "--to-um", "42.5"]);
    assert_eq!(code, Some(0), "{v}");
    let (_, status) = q.stage(&["status"]);
    assert!(
        (um(&status, "piezo", "position_um") - 42.5).abs() < 0.001,
        "{status}"
    );
    eprintln!(
        "qemu: piezo move to 42.5 um, sent to settled: {:.3} s",
        t.elapsed().as_secs_f64()
    );

    // Out of range: refused, nothing moves.
    let (code, v) = q.stage(&["move", "--axis", "piezo", "--to-um", "150"]);
    assert_ne!(code, Some(0), "{v}");
    assert!(v["error"].as_str().unwrap_or("").contains("150"), "{v}");
    let (_, status) = q.stage(&["status"]);
    assert!(
        (um(&status, "piezo", "position_um") - 42.5).abs() < 0.001,
        "{status}"
    );

    // Homing finds the low switch of the in-firmware plant.
    let (code, v) = q.stage(&["home", "--axis", "manipulator", "--timeout-s", "60"]);
    assert_eq!(code, Some(0), "{v}");
    let (_, status) = q.stage(&["status"]);
    let homed = status["axes"]
        .as_array()
        .and_then(|a| a.iter().find(|x| x["axis"] == "manipulator"))
        .map(|x| x["homed"].clone());
    assert_eq!(homed, Some(Value::Bool(true)), "{status}");

    // A move sent without waiting, then stopped: at rest, short of its target.
    let (code, v) = q.stage(&[
        "move",
        "--axis",
        "manipulator",
        "--to-um",
        "5000",
        "--no-wait",
    ]);
    assert_eq!(code, Some(0), "{v}");
    std::thread::sleep(Duration::from_millis(300));
    let (code, v) = q.stage(&["stop"]);
    assert_eq!(code, Some(0), "{v}");
    std::thread::sleep(Duration::from_millis(200));
    let (_, status) = q.stage(&["status"]);
    let at = um(&status, "manipulator", "position_um");
    assert!(at > 100.0 && at < 4_000.0, "stopped at {at} um: {status}");

    // Raw frames: a garbage burst, then a request that is answered.
    let mut raw = Raw::open(&q.port);
    let mut rng = zfocus::rng::SplitMix64::new(24);
    let garbage: Vec<u8> = (0..300).map(|_| rng.next_u64() as u8).collect();
    raw.port.write_all(&garbage).expect("garbage");
    std::thread::sleep(Duration::from_millis(50));
    raw.port.write_all(&[0]).expect("frame end");
    let before = raw.piezo_nm(100);
    assert!((before - 42_500).abs() <= 1, "{before}");

    // A retransmission (the same seq and bytes) is answered from the reply cache: the move
    // runs once.
    let frame = Raw::frame(
        101,
        Wire::MoveBy {
            axis: Axis::Piezo,
            delta_nm: 1_000,
        },
    );
    raw.port.write_all(&frame).expect("write");
    let first = raw.reply(101);
    raw.port.write_all(&frame).expect("write again");
    let again = raw.reply(101);
    assert_eq!(first, again);
    std::thread::sleep(Duration::from_millis(100));
    let after = raw.piezo_nm(102);
    assert!(
        (after - 43_500).abs() <= 1,
        "moved once: {before} -> {after} nm"
    );

    // The watchdog: a manipulator move, then a silent host; the controller stops it.
    let start_um = match raw.call(103, Wire::GetStatus).result {
        Ok(Answer::Status(s)) => s.axes[Axis::Manipulator.index()].expect("m").position_nm,
        other => panic!("{other:?}"),
    };
    let r = raw.call(
        104,
        Wire::MoveBy {
            axis: Axis::Manipulator,
            delta_nm: 10_000_000,
        },
    );
    assert!(r.result.is_ok(), "{r:?}");
    std::thread::sleep(Duration::from_millis(2_500));
    let status = match raw.call(105, Wire::GetStatus).result {
        Ok(Answer::Status(s)) => s,
        other => panic!("{other:?}"),
    };
    let m = status.axes[Axis::Manipulator.index()].expect("m");
    let moved_nm = i64::from(m.position_nm) - i64::from(start_um);
    assert!(!m.moving, "{m:?}");
    assert!(
        moved_nm > 500_000 && moved_nm < 5_000_000,
        "moved {moved_nm} nm of the 10 mm before the watchdog"
    );
    assert!(
        raw.events
            .iter()
            .any(|e| matches!(e, Event::WatchdogStop { .. })),
        "{:?}",
        raw.events
    );
    drop(raw);

    // The focus lock, fed through the pty.
    let (locked_after, err_um) = lock_through(&q.port, 45.0);
    assert!(locked_after.is_some_and(|f| f <= 30), "{locked_after:?}");
    assert!(err_um < 0.02, "piezo {err_um} um from focus");
}

/// The focus lock on the controller at `port`, fed through the pty: an object in focus with
/// the piezo at `focus_um`, its defocus measured from where the controller says the piezo
/// is (as a camera on the piezo-borne platform would see it), 150 frames 10 ms apart.
/// Returns the frames until Locked and the piezo's final distance from focus, um.
fn lock_through(port: &str, focus_um: f64) -> (Option<usize>, f64) {
    use zfocus::Stage as _;
    let mut stage = zfocus::SerialStage::open(port).expect("open");
    // A watchdog stop before is latched until cleared, as on the rig.
    stage.clear_faults().expect("faults cleared");
    stage.focus_lock(true, 0.0).expect("lock engaged");
    let mut locked_after = None;
    for frame in 0..150 {
        let s = stage.status().expect("status");
        let piezo_um = s.axis(zfocus::Axis::Piezo).expect("piezo").position_um;
        let at_us = (s.controller_time_s * 1e6) as u64;
        let sent = stage
            .send_measurement(
                at_us,
                zfocus_protocol::MeasurementKind::Absolute,
                piezo_um - focus_um,
                0.01,
            )
            .expect("measurement");
        assert!(sent.is_ok(), "frame {frame}: {sent:?}");
        let fs = stage.focus_state().expect("focus state");
        if fs.lock == zfocus_protocol::LockPhase::Locked && locked_after.is_none() {
            locked_after = Some(frame + 1);
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    let s = stage.status().expect("status");
    let piezo_um = s.axis(zfocus::Axis::Piezo).expect("piezo").position_um;
    let fs = stage.focus_state().expect("focus state");
    assert_eq!(fs.lock, zfocus_protocol::LockPhase::Locked, "{fs:?}");
    stage.focus_lock(false, 0.0).expect("released");
    (locked_after, (piezo_um - focus_um).abs())
}

/// Round trip of a status request (median, p99 of 300, us), and a piezo move to 30 um sent
/// to settled (s), on the controller at `port`.
fn link_figures(port: &str) -> (f64, f64, f64) {
    use zfocus::Stage as _;
    let mut stage = zfocus::SerialStage::open(port).expect("open");
    let mut rtt: Vec<f64> = (0..300)
        .map(|_| {
            let t = Instant::now();
            stage.status().expect("status");
            t.elapsed().as_secs_f64() * 1e6
        })
        .collect();
    rtt.sort_by(f64::total_cmp);
    let t = Instant::now();
    stage.move_to(zfocus::Axis::Piezo, 30.0).expect("move");
    stage
        .wait_settled(zfocus::AxisSelect::One(zfocus::Axis::Piezo), 5.0)
        .expect("settled");
    (rtt[150], rtt[297], t.elapsed().as_secs_f64())
}

/// The figures side by side: the image under QEMU and the simulated rig (the same
/// controller code compiled for the host), each in real time.
#[test]
#[ignore = "needs qemu-system-arm and the qemu image (ZFOCUS_QEMU_ELF); run by .ci/run"]
fn the_image_and_the_simulated_rig_side_by_side() {
    let q = Qemu::start();
    let rig = zfocus_hil_sim::SimRig::spawn(zfocus_hil_sim::SimConfig::default()).expect("rig");
    for (name, port) in [
        ("qemu image", q.port.as_str()),
        ("simulated rig", rig.port_path()),
    ] {
        let (median_us, p99_us, settle_s) = link_figures(port);
        let (locked_after, err_um) = lock_through(port, 31.0);
        eprintln!(
            "{name}: status round trip median {median_us:.0} us, p99 {p99_us:.0} us; piezo move to 30 um settled in {settle_s:.3} s; lock from 30 to 31 um: locked after {locked_after:?} frames, final error {err_um:.4} um"
        );
        assert!(
            locked_after.is_some_and(|f| f <= 30),
            "{name}: {locked_after:?}"
        );
        assert!(err_um < 0.02, "{name}: {err_um} um");
        assert!(median_us < 5_000.0, "{name}: {median_us} us");
    }
}

/// `zfocus::track::track` on the image under QEMU: the library's tracking loop with the
/// focus lock, a camera that renders platform-a at the defocus the controller reports (the
/// platform rides the piezo, in focus at 50 um), the GPR estimating each frame and the
/// lock acting on it, all through the pty.
#[test]
#[ignore = "needs qemu-system-arm and the qemu image (ZFOCUS_QEMU_ELF); run by .ci/run"]
fn track_locks_the_image_under_qemu() {
    use std::cell::RefCell;
    use std::rc::Rc;
    use zfocus::autofocus::FocusLockStage;
    use zfocus::camera::{Camera, CaptureError};
    use zfocus::frames::Frame;
    use zfocus::stage::{StageSession, StopReport};
    use zfocus::track::{track, TrackOptions, TrackStage};
    use zfocus::{AxisSelect, SerialStage, Stage, StageError, StageInfo, StageStatus};

    /// The one link, shared by the loop (which moves the piezo) and the camera (which
    /// renders where the controller says the piezo is).
    #[derive(Clone)]
    struct Shared(Rc<RefCell<SerialStage>>);
    impl Stage for Shared {
        fn info(&mut self) -> Result<StageInfo, StageError> {
            self.0.borrow_mut().info()
        }
        fn status(&mut self) -> Result<StageStatus, StageError> {
            self.0.borrow_mut().status()
        }
        fn move_to(&mut self, a: zfocus::Axis, um: f64) -> Result<(), StageError> {
            self.0.borrow_mut().move_to(a, um)
        }
        fn move_by(&mut self, a: zfocus::Axis, um: f64) -> Result<(), StageError> {
            self.0.borrow_mut().move_by(a, um)
        }
        fn set_speed(&mut self, a: zfocus::Axis, v: f64) -> Result<(), StageError> {
            self.0.borrow_mut().set_speed(a, v)
        }
        fn stop(&mut self, axes: AxisSelect) -> Result<(), StageError> {
            self.0.borrow_mut().stop(axes)
        }
        fn home(&mut self, a: zfocus::Axis) -> Result<(), StageError> {
            self.0.borrow_mut().home(a)
        }
        fn clear_faults(&mut self) -> Result<(), StageError> {
            self.0.borrow_mut().clear_faults()
        }
        fn wait_settled(&mut self, axes: AxisSelect, t: f64) -> Result<StageStatus, StageError> {
            self.0.borrow_mut().wait_settled(axes, t)
        }
    }
    impl FocusLockStage for Shared {
        fn focus_lock(&mut self, enable: bool, target_um: f64) -> Result<(), StageError> {
            self.0.borrow_mut().focus_lock(enable, target_um)
        }
        fn send_depth(
            &mut self,
            t_us: u64,
            d_um: f64,
            s_um: f64,
        ) -> Result<Result<(), zfocus_protocol::Rejection>, StageError> {
            self.0.borrow_mut().send_depth(t_us, d_um, s_um)
        }
        fn focus_state(&mut self) -> Result<zfocus_protocol::FocusState, StageError> {
            FocusLockStage::focus_state(&mut *self.0.borrow_mut())
        }
    }
    impl StageSession for Shared {
        fn elapsed(&self) -> Duration {
            StageSession::elapsed(&*self.0.borrow())
        }
        fn motion_started(&self) -> bool {
            self.0.borrow().motion_started()
        }
        fn stop_started(&mut self) -> StopReport {
            self.0.borrow_mut().stop_started()
        }
    }
    impl TrackStage for Shared {
        fn pause(&mut self, d: Duration) -> Result<(), StageError> {
            TrackStage::pause(&mut *self.0.borrow_mut(), d)
        }
        fn measurement(
            &mut self,
            t_us: u64,
            kind: zfocus_protocol::MeasurementKind,
            v_um: f64,
            s_um: f64,
        ) -> Result<Result<(), zfocus_protocol::Rejection>, StageError> {
            TrackStage::measurement(&mut *self.0.borrow_mut(), t_us, kind, v_um, s_um)
        }
        fn retransmissions(&mut self) -> u64 {
            TrackStage::retransmissions(&mut *self.0.borrow_mut())
        }
        fn loop_location(&self) -> &'static str {
            "controller"
        }
    }

    /// Renders platform-a where the controller reports the piezo, stamped with the
    /// controller's time of that report.
    struct PlatformCamera {
        stage: Shared,
        renderer: zfocus::sim::SceneRenderer,
        frames: usize,
    }
    impl Camera for PlatformCamera {
        fn capture(&mut self) -> Result<Frame, CaptureError> {
            let s = self.stage.status().map_err(|e| CaptureError::Stalled {
                camera: format!("qemu platform camera: {e}"),
                waited_s: 0.0,
            })?;
            let piezo_um = s
                .axis(zfocus::Axis::Piezo)
                .map_or(f64::NAN, |a| a.position_um);
            self.frames += 1;
            let raw = self
                .renderer
                .render(piezo_um - 50.0, None, 7 + self.frames as u64)
                .map_err(|e| CaptureError::Stalled {
                    camera: format!("qemu platform camera: {e}"),
                    waited_s: 0.0,
                })?;
            Ok(zfocus::sim::camera::to_frame(
                raw,
                self.frames,
                s.controller_time_s,
                None,
            ))
        }
        fn controller_time_us(&self, frame: &Frame) -> Option<u64> {
            Some((frame.timestamp_s * 1e6).round() as u64)
        }
    }

    let q = Qemu::start();
    let stage = Shared(Rc::new(RefCell::new(
        SerialStage::open(&q.port).expect("open"),
    )));
    let mut s = stage.clone();
    // From 0.6 um off focus.
    s.move_to(zfocus::Axis::Piezo, 50.6).expect("move");
    s.wait_settled(AxisSelect::One(zfocus::Axis::Piezo), 5.0)
        .expect("settled");
    let mut camera = PlatformCamera {
        stage: stage.clone(),
        renderer: zfocus::sim::camera::renderer_for(
            zfocus::sim::Scene::by_name("platform-a").expect("scene"),
        )
        .expect("renderer"),
        frames: 0,
    };
    let mut est = crate::support::platform_gpr_estimator();
    let t = Instant::now();
    let run = track(
        &mut s,
        &mut camera,
        &mut est,
        &TrackOptions {
            estimator: zfocus::hybrid::Estimator::Gpr,
            frames: 150,
            lock_target_um: Some(0.0),
            latency: Duration::ZERO,
            keep_estimates: false,
        },
    )
    .expect("track");
    let status = s.status().expect("status");
    let piezo_um = status.axis(zfocus::Axis::Piezo).expect("piezo").position_um;
    let residual = run.estimated_lock_residual_um(0.0);
    eprintln!(
        "qemu track: 150 frames in {:.1} s, locked after {:?} frames, {} losses, estimated residual {residual:.4} um, piezo at {piezo_um:.4} um (focus 50)",
        t.elapsed().as_secs_f64(),
        run.frames_to_lock,
        run.lock_losses
    );
    assert_eq!(run.lock_losses, 0);
    assert!(
        run.frames_to_lock.is_some_and(|f| f <= 20),
        "{:?}",
        run.frames_to_lock
    );
    assert!(residual < 0.05, "{residual}");
    assert!(
        (piezo_um - 50.0).abs() < 0.1,
        "the piezo ended at {piezo_um} um"
    );
}
