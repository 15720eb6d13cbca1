//! Issue 22: the lab's own stages. The host's vendor drivers (PI GCS 2, Sutter MP-285)
//! against the simulator's byte-exact emulators over real ptys, on the stepped clock,
//! with the plant's truth as the referee: a composite rig, refusals before any byte is
//! sent, a vendor error surfaced with its code, an emulator that dies mid-move, and
//! autofocus on the emulated PI piezo.

use std::time::{Duration as WallDuration, Instant as WallInstant};

use zfocus::autofocus::{
    run, BrentOptions, DepthEstimator, FocuserConfig, LockOptions, SingleShotOptions, Strategy,
};
use zfocus::composite::{AxisDevice, CompositeStage, DeviceSpec, VendorKind};
use zfocus::sim::rig::{RigCamera, RigCameraConfig};
use zfocus::sim::SimClock;
use zfocus::{Axis, AxisSelect, Stage as _, StageError};
use zfocus_firmware::Instant;
use zfocus_hil_sim::camera::Scene;
use zfocus_hil_sim::emulate::pi_gcs::{PiE709, PiE709Config};
use zfocus_hil_sim::emulate::{Device, DeviceKind};
use zfocus_hil_sim::plant::Plant;
use zfocus_hil_sim::{SimConfig, SimRig};

fn emulator(kind: DeviceKind) -> SimRig {
    SimRig::emulate_kind(SimConfig::stepped(), kind).expect("emulator")
}

/// The driver for `kind` on `rig`'s pty, waiting on the rig's clock.
fn device(kind: VendorKind, rig: &SimRig) -> AxisDevice {
    DeviceSpec {
        kind,
        path: rig.port_path().to_owned(),
    }
    .open(Box::new(SimClock::of(rig)))
    .expect("driver")
}

/// A composite rig of the drivers on `piezo`'s and `manipulator`'s emulators, on the
/// first one's clock.
fn composite(piezo: Option<&SimRig>, manipulator: Option<&SimRig>) -> CompositeStage {
    let clock = piezo.or(manipulator).expect("a device");
    CompositeStage::with_clock(
        piezo.map(|r| device(VendorKind::PiGcs, r)),
        manipulator.map(|r| device(VendorKind::Mp285, r)),
        Box::new(SimClock::absolute(clock)),
    )
    .expect("rig")
}

fn bytes_to_device(rig: &SimRig) -> u64 {
    rig.link_stats().expect("stats").to_controller.bytes_in
}

#[test]
fn the_composite_rig_moves_each_axis_on_its_own_controller() {
    let (pi, mp) = (emulator(DeviceKind::PiE709), emulator(DeviceKind::Mp285));
    let mut stage = composite(Some(&pi), Some(&mp));
    let info = stage.info().expect("info");
    assert_eq!(info.axes.len(), 2);
    let piezo = info.axis(Axis::Piezo).expect("piezo");
    assert_eq!((piezo.min_um, piezo.max_um), (0.0, 100.0), "TMN?/TMX?");
    assert!(!info.watchdog_timeout_s.is_finite(), "no zfocus watchdog");

    stage.move_to(Axis::Piezo, 42.5).expect("move piezo");
    let status = stage
        .wait_settled(AxisSelect::One(Axis::Piezo), 2.0)
        .expect("piezo settles");
    let p = status.axis(Axis::Piezo).expect("piezo");
    assert!((p.position_um - 42.5).abs() < 0.02, "{p:?}");
    assert!((pi.truth().piezo_nm - 42_500.0).abs() < 20.0);

    let z0 = mp.truth().manipulator_nm;
    stage
        .move_by(Axis::Manipulator, 50.0)
        .expect("move manipulator");
    stage
        .wait_settled(AxisSelect::One(Axis::Manipulator), 5.0)
        .expect("manipulator settles");
    let moved = mp.truth().manipulator_nm - z0;
    assert!((moved - 50_000.0).abs() <= 40.0, "moved {moved} nm");
    let status = stage.status().expect("status");
    let m = status.axis(Axis::Manipulator).expect("manipulator");
    assert!(
        !m.moving && (m.position_um - (z0 / 1000.0 + 50.0)).abs() < 0.05,
        "{m:?}"
    );
    assert!(pi.truth().dac_writes > 0);
}

#[test]
fn targets_outside_the_soft_limits_are_refused_before_any_byte_is_sent() {
    let (pi, mp) = (emulator(DeviceKind::PiE709), emulator(DeviceKind::Mp285));
    let mut stage = composite(Some(&pi), Some(&mp));
    let (sent_pi, sent_mp) = (bytes_to_device(&pi), bytes_to_device(&mp));
    for (axis, target) in [
        (Axis::Piezo, 150.0),
        (Axis::Piezo, -0.5),
        (Axis::Piezo, f64::NAN),
        (Axis::Manipulator, 25_000.5),
        (Axis::Manipulator, -10.0),
    ] {
        let e = stage.move_to(axis, target).expect_err("refused");
        assert!(
            matches!(e, StageError::Refused { .. } | StageError::Value(_)),
            "{axis} {target}: {e}"
        );
    }
    let e = stage
        .move_by(Axis::Piezo, 1_000.0)
        .expect_err("relative too");
    assert!(e.to_string().contains("nothing moved"), "{e}");
    assert_eq!(bytes_to_device(&pi), sent_pi, "no byte reached the PI");
    assert_eq!(bytes_to_device(&mp), sent_mp, "no byte reached the MP-285");
    assert!(!stage.motion_started());
    assert_eq!(pi.truth().dac_writes, 0);
}

/// An E-709 whose servo someone switches off from the front panel at `at`.
struct PanelSwitch {
    inner: PiE709,
    at: Instant,
    done: bool,
}

impl Device for PanelSwitch {
    fn receive(&mut self, bytes: &[u8], at: Instant, plant: &mut Plant) {
        self.inner.receive(bytes, at, plant);
    }
    fn poll(&mut self, at: Instant, plant: &mut Plant) {
        if !self.done && at >= self.at {
            self.done = true;
            // A local command: no reply goes to the host.
            self.inner.receive(b"SVO 1 0\n", at, plant);
        }
        self.inner.poll(at, plant);
    }
    fn poll_at(&self) -> Option<Instant> {
        let panel = (!self.done).then_some(self.at);
        [self.inner.poll_at(), panel].into_iter().flatten().min()
    }
    fn take_output(&mut self, at: Instant, out: &mut Vec<u8>) {
        self.inner.take_output(at, out);
    }
    fn name(&self) -> &'static str {
        "pi-e709"
    }
    fn baud(&self) -> u32 {
        self.inner.baud()
    }
}

#[test]
fn a_move_the_vendor_controller_refuses_is_reported_with_its_code_and_reason() {
    let pi = SimRig::emulate(SimConfig::stepped(), |plant, now| {
        Box::new(PanelSwitch {
            inner: PiE709::new(PiE709Config::default(), plant, now),
            at: Instant::from_micros(200_000),
            done: false,
        })
    })
    .expect("emulator");
    let mut stage = composite(Some(&pi), None);
    stage
        .move_to(Axis::Piezo, 20.0)
        .expect("servo on, first move");
    stage
        .wait_settled(AxisSelect::One(Axis::Piezo), 1.0)
        .expect("settles");
    pi.advance(zfocus_firmware::Duration::from_millis(300));
    let before = pi.truth().piezo_drive_nm;
    let e = stage.move_to(Axis::Piezo, 30.0).expect_err("servo off");
    let text = e.to_string();
    assert!(matches!(e, StageError::Refused { .. }), "{e:?}");
    assert!(text.contains("PI GCS error 5"), "{text}");
    pi.advance(zfocus_firmware::Duration::from_millis(50));
    assert_eq!(pi.truth().piezo_drive_nm, before, "nothing moved");
}

#[test]
fn an_emulator_that_dies_mid_move_is_reported_and_nothing_hangs() {
    let mp = emulator(DeviceKind::Mp285);
    let mut stage = CompositeStage::with_clock(
        None,
        Some(device(VendorKind::Mp285, &mp)),
        Box::new(zfocus::clock::WallClock::default()),
    )
    .expect("rig");
    // 1000 um at the MP-285's power-up 200 um/s: 5 s of device time.
    stage.move_by(Axis::Manipulator, 1_000.0).expect("move");
    mp.advance(zfocus_firmware::Duration::from_millis(500));
    let z = mp.truth().manipulator_nm;
    mp.shutdown();
    let t0 = WallInstant::now();
    let e = stage
        .wait_settled(AxisSelect::One(Axis::Manipulator), 10.0)
        .expect_err("the device is gone");
    assert!(
        t0.elapsed() < WallDuration::from_secs(5),
        "gave up in {:?}",
        t0.elapsed()
    );
    let text = e.to_string();
    assert!(!text.is_empty());
    // The stop the host sends on the way out fails too, and says so; nothing panics.
    let stop = stage.stop_started();
    assert!(
        !matches!(stop, zfocus::stage::StopReport::Stopped { .. }),
        "a stop cannot be acknowledged by a dead device: {stop:?}"
    );
    assert!(z > 3_000_000.0, "it was moving: {z}");
}

fn camera(rig: &SimRig) -> RigCamera<'_> {
    RigCamera::new(
        rig,
        Scene::by_name("platform-a").expect("scene"),
        RigCameraConfig {
            focus_um: 50.0,
            fps: 50.0,
            seed: 7,
        },
    )
    .expect("camera")
}

#[test]
fn autofocus_runs_on_the_emulated_pi_piezo() {
    let model = crate::support::platform_model("platform-a");
    let estimator = DepthEstimator::new(model.clone()).expect("estimator");
    for (strategy, with_model, start_um, tol_um, max_frames) in [
        (
            Strategy::SingleShot(SingleShotOptions::default()),
            true,
            2.0,
            0.1,
            3,
        ),
        // Model-free, as on the zfocus rig's test.
        (
            Strategy::Brent(BrentOptions::default()),
            false,
            1.5,
            1.0,
            30,
        ),
        // The lock runs in the host here: the firmware's filter and lock, the PI's servo.
        (Strategy::Lock(LockOptions::default()), true, 2.0, 0.1, 150),
    ] {
        let pi = emulator(DeviceKind::PiE709);
        let mut stage = composite(Some(&pi), None);
        stage.move_to(Axis::Piezo, 50.0 + start_um).expect("start");
        stage
            .wait_settled(AxisSelect::One(Axis::Piezo), 2.0)
            .expect("settled");
        let mut cam = camera(&pi);
        let o = run(
            &mut stage,
            &mut cam,
            with_model.then_some(&estimator),
            FocuserConfig::default(),
            &strategy,
        )
        .expect("autofocus");
        // Released and held: the loop's last target stays.
        stage
            .wait_settled(AxisSelect::One(Axis::Piezo), 1.0)
            .expect("settled");
        let d = pi.truth().piezo_nm / 1000.0 - 50.0;
        assert!(o.converged, "{strategy:?}: {:?}", o.details);
        assert!(d.abs() <= tol_um, "{strategy:?}: ended {d} um off");
        assert!(o.frames <= max_frames, "{strategy:?}: {} frames", o.frames);
    }
}

mod lock_under_drift {
    use super::*;
    use zfocus::hybrid::{Estimator, HybridEstimator};
    use zfocus::sim::camera::{renderer_for, Mount, RigStage, SimCamera, SimCameraConfig};
    use zfocus::sim::{SimSession, Trajectory};
    use zfocus::track::{track, TrackOptions, TrackRun, TrackStage};

    fn estimator() -> HybridEstimator {
        crate::support::platform_gpr_estimator()
    }

    /// Issue 5's lock case on `rig` through `stage`: the object 2 um off, drifting at
    /// 1 um/s plus a 0.5 um, 5 s sine, 100 frames/s for 4 s, the lock engaged at 0.
    fn run(stage: &mut impl TrackStage, rig: &SimRig, seed: u64) -> TrackRun {
        stage.move_to(Axis::Piezo, 50.0).unwrap();
        stage
            .wait_settled(AxisSelect::One(Axis::Piezo), 2.0)
            .unwrap();
        let object = Trajectory::Sine {
            center_um: 2.0,
            amplitude_um: 0.5,
            period_s: 5.0,
        }
        .with_drift(1.0);
        let mut camera = SimCamera::new(
            renderer_for(Scene::by_name("platform-a").unwrap()).unwrap(),
            RigStage::new(rig),
            SimCameraConfig {
                object,
                focal_plane_z_um: 50.0,
                mount: Mount::Piezo,
                pose: None,
                fps: 100.0,
                frames: Some(400),
                seed,
            },
        );
        track(
            stage,
            &mut camera,
            &mut estimator(),
            &TrackOptions {
                estimator: Estimator::Gpr,
                frames: 400,
                lock_target_um: Some(0.0),
                latency: std::time::Duration::from_millis(2),
                keep_estimates: false,
            },
        )
        .unwrap()
    }

    #[test]
    fn the_host_lock_on_the_emulated_pi_holds_a_drifting_object_as_the_controller_does() {
        {
            let seed = 5;
            let sim = SimSession::stepped().unwrap();
            let mut zstage = sim.stage().unwrap();
            let on_controller = run(&mut zstage, sim.rig(), seed);

            let pi = emulator(DeviceKind::PiE709);
            let mut vstage = composite(Some(&pi), None);
            assert_eq!(vstage.loop_location(), "host");
            let in_host = run(&mut vstage, &pi, seed);

            let (c, h) = (
                on_controller.lock_residual_um(0.0),
                in_host.lock_residual_um(0.0),
            );
            eprintln!(
                "seed {seed}: residual {c:.4} um on the controller, {h:.4} um in the host; \
                 frames to lock {:?} / {:?}",
                on_controller.frames_to_lock, in_host.frames_to_lock
            );
            assert_eq!(in_host.lock_losses, 0, "{:?}", in_host.lost_reasons);
            assert!(in_host.frames_to_lock.is_some_and(|f| f <= 10));
            // Issue 22: within 1.5x of the zfocus controller's run; issue 5's 0.05 um.
            assert!(
                h <= 1.5 * c && h <= 0.05,
                "host {h} um vs controller {c} um"
            );
        }
    }
}

mod pipette_on_the_mp285 {
    use super::*;
    use zfocus::cnn::{BackendChoice, Classifier};
    use zfocus::servo::{bench, ServoBench, ServoOptions};
    use zfocus::sim::SimSession;

    const FOCUS_UM: f64 = 12_500.0;

    fn classifier() -> Classifier {
        let model =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/pipette-depth.onnx");
        Classifier::load(&model, BackendChoice::Tract).expect("the pipette model loads")
    }

    fn camera(rig: &SimRig) -> RigCamera<'_> {
        RigCamera::pipette_rendered_by(
            rig,
            crate::support::pipette_renderer(),
            RigCameraConfig {
                focus_um: FOCUS_UM,
                fps: 10.0,
                seed: 11,
            },
        )
        .expect("camera")
    }

    fn run(stage: &mut dyn zfocus::Stage, rig: &SimRig, starts: &[f64]) -> ServoBench {
        let mut cam = camera(rig);
        bench(
            stage,
            &mut cam,
            &mut classifier(),
            FOCUS_UM,
            starts,
            &ServoOptions::with_floor(FOCUS_UM - 150.0),
            |_, _| {},
        )
        .expect("bench")
    }

    /// Issue 22: the servo on the emulated MP-285 (9600 baud) as on the zfocus rig: the
    /// same successes and frames; each 9600-baud move costs its 14.6 ms of bytes.
    #[test]
    fn the_pipette_servo_on_the_emulated_mp285_matches_the_zfocus_rig() {
        let starts = [110.0, -118.0, 21.0];
        let sim = SimSession::spawn(SimConfig {
            seed: 11,
            ..SimConfig::stepped()
        })
        .expect("rig");
        let mut zstage = sim.stage().expect("stage");
        let on_zfocus = run(&mut zstage, sim.rig(), &starts);

        let mp = emulator(DeviceKind::Mp285);
        let mut vstage = composite(None, Some(&mp));
        // The MP-285 powers up 3 mm above its low limit: park it at the focus first.
        vstage.set_speed(Axis::Manipulator, 2_000.0).expect("V");
        vstage.move_to(Axis::Manipulator, FOCUS_UM).expect("park");
        vstage
            .wait_settled(AxisSelect::One(Axis::Manipulator), 10.0)
            .expect("parked");
        let piezo_before = mp.truth().piezo_nm;
        let on_mp285 = run(&mut vstage, &mp, &starts);

        for (z, v) in on_zfocus.outcomes.iter().zip(&on_mp285.outcomes) {
            eprintln!(
                "start {:+.1} um: zfocus {} frames, {:.2} um, {:.2} s; MP-285 {} frames, {:.2} um, {:.2} s",
                z.start_defocus_um.unwrap_or(f64::NAN),
                z.frames,
                z.final_defocus_um.unwrap_or(f64::NAN),
                z.elapsed_s,
                v.frames,
                v.final_defocus_um.unwrap_or(f64::NAN),
                v.elapsed_s
            );
            assert!(v.converged, "{v:?}");
            assert!(v.lowest_um >= v.floor_um);
            assert!(
                v.frames.abs_diff(z.frames) <= 1,
                "{} frames vs {}",
                v.frames,
                z.frames
            );
        }
        assert_eq!(on_mp285.successes, on_zfocus.successes);
        assert_eq!(on_mp285.successes, starts.len());
        assert_eq!(
            mp.truth().piezo_nm,
            piezo_before,
            "nothing but the manipulator"
        );
    }
}

/// Ctrl-C and SIGTERM on `zfocus stage --manipulator mp285:PTY move` while it waits for a
/// 5 s move on the emulated MP-285 (real time, the wall-clock path): the process sends the
/// MP-285's stop (0x03), says so, and exits 130 or 143; the device is at rest, short of
/// the target, the moment the process has gone (a vendor controller has no watchdog to do
/// it instead).
#[test]
fn a_signal_on_a_vendor_move_stops_the_device_before_exit() {
    use nix::sys::signal::{kill, Signal};
    use nix::unistd::Pid;
    use std::process::{Command, Stdio};

    let mp = SimRig::emulate_kind(SimConfig::default(), DeviceKind::Mp285).expect("emulator");
    for (signal, code, name) in [
        (Signal::SIGINT, 130, "SIGINT (Ctrl-C)"),
        (Signal::SIGTERM, 143, "SIGTERM"),
    ] {
        let start_nm = mp.truth().manipulator_nm;
        let spec = format!("mp285:{}", mp.port_path());
        // 1000 um at the MP-285's power-up 200 um/s.
        let child = Command::new(env!("CARGO_BIN_EXE_zfocus"))
            .args([
                "stage",
                "--manipulator",
                &spec,
                "move",
                "--axis",
                "manipulator",
                "--by-um",
                "1000",
            ])
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("spawn zfocus");
        let t0 = WallInstant::now();
        while (mp.truth().manipulator_nm - start_nm).abs() < 20_000.0 {
            assert!(
                t0.elapsed() < WallDuration::from_secs(10),
                "the move never started"
            );
            std::thread::sleep(WallDuration::from_millis(5));
        }
        kill(Pid::from_raw(child.id() as i32), signal).expect("signal");
        let out = child.wait_with_output().expect("output");
        let at_exit = mp.truth().manipulator_nm;
        let e = String::from_utf8_lossy(&out.stderr).into_owned();
        assert_eq!(out.status.code(), Some(code), "{name}: {e}");
        assert!(e.contains(&format!("interrupted by {name}")), "{name}: {e}");
        assert!(e.contains("stop of manipulator"), "{name}: {e}");
        std::thread::sleep(WallDuration::from_millis(200));
        let later = mp.truth().manipulator_nm;
        assert!(
            (later - at_exit).abs() <= 40.0,
            "{name}: still moving after exit: {at_exit} -> {later} nm"
        );
        let moved_um = (at_exit - start_nm) / 1000.0;
        assert!(
            moved_um > 20.0 && moved_um < 900.0,
            "{name}: moved {moved_um:.1} of 1000 um"
        );
    }
}

#[test]
fn the_servo_runs_on_an_emulated_mpc200_through_the_command_line() {
    // `servo --sim --emulate mpc200`: the simulated rig's manipulator on an emulated
    // Sutter MPC-200 (128000 baud), driven by the host's driver. The same start on the
    // zfocus rig takes 5 frames and ends at +2.76 um (the same classifier and frames).
    let o = crate::support::zfocus(&[
        "servo",
        "--sim",
        "--emulate",
        "mpc200",
        "--start-um",
        "-80",
        "--roi-offset-um",
        "-14.7",
        "--json",
    ]);
    assert!(o.status.success(), "{}", crate::support::stderr(&o));
    let v = crate::support::one_json_object(&o);
    let rig = v["rig"].as_str().expect("rig");
    assert!(
        rig.contains("mpc200 (128000 baud; the loop runs in the host)"),
        "{rig}"
    );
    let out = &v["outcome"];
    assert_eq!(out["converged"], true);
    assert_eq!(out["frames"], 5);
    let d = out["final_defocus_um"].as_f64().expect("true defocus");
    assert!(d.abs() <= 5.0, "{d}");
    assert!(out["lowest_um"].as_f64().unwrap() >= out["floor_um"].as_f64().unwrap());
    // On the host's clock the run took the MPC-200's serial time, and some: above the
    // four frames' 0.4 s at 10 frames/s.
    let t = out["elapsed_s"].as_f64().unwrap();
    assert!((0.4..2.0).contains(&t), "{t}");

    // The servo moves the manipulator: a piezo controller is refused by name.
    let o = crate::support::zfocus(&[
        "servo",
        "--sim",
        "--emulate",
        "pi-e709",
        "--start-um",
        "10",
        "--json",
    ]);
    assert_eq!(o.status.code(), Some(2));
    let e = crate::support::one_json_object(&o)["error"]
        .as_str()
        .unwrap()
        .to_owned();
    assert!(e.contains("the PI E-709 drives the piezo"), "{e}");
}

/// Feeds `stage`'s filter 60 noisy measurements of an object moving at 20 um/s, one every
/// 10 ms of `rig`'s time, and returns the filter's defocus after each, nm.
fn filtered(stage: &mut dyn zfocus::track::TrackStage, rig: &SimRig) -> Vec<f32> {
    let mut out = Vec::new();
    for i in 0..60u32 {
        stage
            .pause(WallDuration::from_millis(10))
            .expect("time passes");
        let t_us = rig.now().as_micros();
        // A fixed, deterministic "noise" of +-15 nm.
        let noise = 0.015 * f64::from(((i * 7919) % 13) as i32 - 6) / 6.0;
        let value = 0.02 * f64::from(i) + noise;
        let accepted = stage
            .measurement(
                t_us,
                zfocus_protocol::MeasurementKind::Absolute,
                value,
                0.02,
            )
            .expect("sent");
        assert!(accepted.is_ok(), "frame {i}: {accepted:?}");
        out.push(stage.focus_state().expect("state").defocus_nm);
    }
    out
}

#[test]
fn the_host_filter_takes_the_controllers_tuning_and_refuses_what_it_refuses() {
    // Issue 22: `track --piezo ... --process-noise Q` retunes the host's filter as it
    // retunes a zfocus controller's; the two then give the same estimates.
    use zfocus::sim::SimSession;
    let tuned = zfocus_protocol::FilterTuning {
        process_noise_nm2_per_s3: 1.0e11,
        ..zfocus_firmware::default_filter_tuning()
    };
    let sim = SimSession::stepped().expect("rig");
    let mut controller = sim.stage().expect("stage");
    controller
        .set_filter_tuning(tuned)
        .expect("controller tuned");
    let on_controller = filtered(&mut controller, sim.rig());

    let pi = emulator(DeviceKind::PiE709);
    let mut host = composite(Some(&pi), None);
    host.set_filter_tuning(tuned).expect("host tuned");
    let in_host = filtered(&mut host, &pi);

    let pi_default = emulator(DeviceKind::PiE709);
    let mut default = composite(Some(&pi_default), None);
    let by_default = filtered(&mut default, &pi_default);

    let worst = on_controller
        .iter()
        .zip(&in_host)
        .map(|(c, h)| (c - h).abs())
        .fold(0.0f32, f32::max);
    // Within 1 nm: the controller compensates the piezo's sensed position (0.5 nm RMS of
    // sensor noise on the zfocus rig), the host its commanded one.
    assert!(worst <= 1.0, "host and controller differ by {worst} nm");
    let apart = by_default
        .iter()
        .zip(&in_host)
        .map(|(d, h)| (d - h).abs())
        .fold(0.0f32, f32::max);
    assert!(apart >= 8.0, "the tuning changed nothing ({apart} nm)");

    // What the controller refuses, the host refuses: a bad value, offload, and any
    // retuning while the lock holds the focus.
    let bad = zfocus_protocol::FilterTuning {
        process_noise_nm2_per_s3: f32::NAN,
        ..tuned
    };
    let e = host.set_filter_tuning(bad).expect_err("NaN");
    assert!(matches!(e, StageError::Refused { .. }), "{e}");
    let offload = zfocus_protocol::LockTuning {
        offload_band_nm: 10_000,
        ..zfocus_firmware::default_lock_tuning()
    };
    assert!(host.set_lock_tuning(offload).is_err());
    use zfocus::autofocus::FocusLockStage as _;
    host.focus_lock(true, 0.0).expect("lock engaged");
    let e = host.set_filter_tuning(tuned).expect_err("busy");
    assert!(e.to_string().contains("filter tuning refused"), "{e}");
    host.focus_lock(false, 0.0).expect("released");
    host.set_filter_tuning(tuned).expect("free again");
}

#[test]
fn a_rig_file_names_both_controllers_of_one_emulated_rig() {
    // One emulator process, two devices on one plant (zfocus-sim serve --emulate
    // pi-e709,mp285 does the same), named once in a rig file for every command.
    let sim = zfocus::sim::EmulatedSession::spawn(
        zfocus_hil_sim::SimConfig::default(),
        &[DeviceKind::PiE709, DeviceKind::Mp285],
    )
    .expect("emulators");
    let specs = sim.specs();
    assert_eq!(specs.len(), 2);
    let dir = crate::support::Scratch::new("rig-file");
    let file = dir.path("rig.toml");
    std::fs::write(
        &file,
        format!(
            "# the lab's rig\npiezo = \"{}\"\nmanipulator = \"{}\"\n",
            specs[0], specs[1]
        ),
    )
    .expect("rig file");
    let stage = |args: &[&str]| {
        let mut all = vec!["stage", "--rig", &file, "--json"];
        all.extend_from_slice(args);
        let o = crate::support::zfocus(&all);
        (o.status.code(), crate::support::one_json_object(&o))
    };
    let (code, info) = stage(&["info"]);
    assert_eq!(code, Some(0), "{info}");
    assert_eq!(info["axes"].as_array().map(Vec::len), Some(2), "{info}");

    let before = sim.rig().truth();
    let (code, v) = stage(&["move", "--axis", "piezo", "--to-um", "20"]);
    assert_eq!(code, Some(0), "{v}");
    let (code, v) = stage(&["move", "--axis", "manipulator", "--by-um", "100"]);
    assert_eq!(code, Some(0), "{v}");
    let after = sim.rig().truth();
    assert!(
        (after.piezo_nm - 20_000.0).abs() < 20.0,
        "{}",
        after.piezo_nm
    );
    let moved = after.manipulator_nm - before.manipulator_nm;
    assert!((moved - 100_000.0).abs() < 50.0, "{moved}");

    // A flag wins over the file: --manipulator names another (absent) device, so only
    // that device is tried, and the failure names it.
    let (code, v) = stage(&["--manipulator", "mpc200:/nonexistent/tty", "status"]);
    assert_eq!(code, Some(1), "{v}");
    assert!(
        v["error"].as_str().unwrap().contains("/nonexistent/tty"),
        "{v}"
    );
    // --sim and a rig file exclude each other.
    let (code, v) = stage(&["--sim", "status"]);
    assert_eq!(code, Some(2), "{v}");
    assert!(
        v["error"].as_str().unwrap().contains("excludes --sim"),
        "{v}"
    );
}
