//! Live GenICam cameras (issue 19), with the `genicam` build: the simulated rig's camera
//! served as a GigE Vision camera on loopback (`zfocus_hil_sim::gige`, aravis's fake
//! GigE Vision device drawing the rig's optics), and `zfocus` reaching it as it would a
//! real camera: discovery, description, grabbing, the settings it refuses, the faults of
//! a real camera (a camera that goes away, lost packets), and the two-process rig (a
//! pty and a GigE Vision stream, nothing else) tracking with the lock.
//!
//! These are the project's other wall-clock tests besides `safety_motion`: a GigE Vision
//! stream runs in real time. Their assertions are outcomes with margins (frames
//! delivered, errors named, the lock's true residual from the rig's own truth), not
//! timings. One camera serves at a time (it holds UDP port 3956), so they take a lock.

use std::process::{Command, Stdio};
use std::sync::{Mutex, MutexGuard};
use std::time::{Duration, Instant};

use serde_json::Value;
use zfocus::camera::genicam::{GenicamCamera, GenicamSettings};
use zfocus::camera::pixels::PixelFormat;
use zfocus::camera::CaptureError;
use zfocus::sim::{SimConfig, SimSession, Trajectory};
use zfocus_hil_sim::gige::{GigeConfig, GigeServer};

use crate::support::{one_json_object, stderr, track_model_file, zfocus, Scratch};

/// One served camera at a time.
fn one_at_a_time() -> MutexGuard<'static, ()> {
    static LOCK: Mutex<()> = Mutex::new(());
    LOCK.lock().unwrap_or_else(|p| p.into_inner())
}

/// A real-time rig with its piezo at the focus (50 um), and its camera served on
/// loopback as `Aravis-Fake-<serial>`, the object moving along `object`.
fn served(serial: &str, object: Trajectory) -> (SimSession, GigeServer) {
    let sim = SimSession::spawn(SimConfig::default()).expect("rig");
    {
        use zfocus::Stage as _;
        let mut stage = sim.stage().expect("stage");
        stage.move_to(zfocus::Axis::Piezo, 50.0).expect("move");
        stage
            .wait_settled(zfocus::AxisSelect::One(zfocus::Axis::Piezo), 5.0)
            .expect("settle");
    }
    let server = platform_camera(sim.rig(), serial, object);
    (sim, server)
}

/// `rig`'s camera on platform-a served on loopback as `Aravis-Fake-<serial>`.
fn platform_camera(rig: &zfocus_hil_sim::SimRig, serial: &str, object: Trajectory) -> GigeServer {
    GigeServer::start(
        rig.clock(),
        GigeConfig {
            scene: zfocus::sim::Scene::by_name("platform-a").expect("scene"),
            object,
            seed: 3,
            interface: "127.0.0.1".into(),
            serial: serial.into(),
            sensor_px: None,
        },
    )
    .expect("the camera serves on loopback")
}

/// `zfocus track --port PORT --camera CAMERA --model MODEL --fps 50 --lock --json` for
/// `duration_s`, in another process, its output piped (`port` may also be `--piezo`'s
/// `pi-gcs:PATH`).
fn track_with_lock(port: &str, camera: &str, model: &str, duration_s: &str) -> std::process::Child {
    let rig = if port.starts_with("pi-gcs:") {
        "--piezo"
    } else {
        "--port"
    };
    Command::new(env!("CARGO_BIN_EXE_zfocus"))
        .args([
            "track",
            rig,
            port,
            "--camera",
            camera,
            "--model",
            model,
            "--fps",
            "50",
            "--duration-s",
            duration_s,
            "--lock",
            "--json",
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("zfocus track")
}

fn still() -> Trajectory {
    Trajectory::Static { z_um: 0.0 }
}

#[test]
fn a_served_camera_is_listed_described_and_grabbed() {
    let _one = one_at_a_time();
    let (sim, server) = served("LIST1", still());
    let id = server.id().to_owned();
    assert_eq!(id, "Aravis-Fake-LIST1");

    let o = zfocus(&["camera", "list", "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v = one_json_object(&o);
    let cams = v["cameras"].as_array().expect("cameras");
    assert!(
        cams.iter()
            .any(|c| c["id"] == id.as_str() && c["protocol"] == "GigEVision"),
        "{v}"
    );

    let camera = format!("gige:{id}");
    let o = zfocus(&["camera", "info", "--camera", &camera, "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let d = one_json_object(&o);
    assert_eq!(d["sensor_px"], serde_json::json!([256, 256]));
    assert_eq!(d["region"]["width"], 256);
    let formats: Vec<&str> = d["pixel_formats"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(Value::as_str)
        .collect();
    assert!(
        formats.contains(&"Mono8") && formats.contains(&"Mono16"),
        "{formats:?}"
    );

    let dir = Scratch::new("gige-grab");
    let out = dir.path("g.tif");
    let o = zfocus(&[
        "camera",
        "grab",
        "--camera",
        &camera,
        "--count",
        "20",
        "--fps",
        "50",
        "--pixel-format",
        "Mono16",
        "--out",
        &out,
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let g = one_json_object(&o);
    assert_eq!(g["frames"], 20);
    assert_eq!(g["pixel_format"], "Mono16");
    assert_eq!(g["stream"]["incomplete"], 0, "{g}");
    // The stack reads back as 20 16-bit frames of the sensor's size, and the CSV has
    // one row each, in time order, 20 ms apart (the median: one frame may be late on a
    // busy machine).
    let mut src = zfocus::frames::open(std::path::Path::new(&out)).expect("stack");
    let mut n = 0;
    while let Some(f) = zfocus::frames::FrameSource::next_frame(&mut *src).expect("frame") {
        assert_eq!((f.width_px, f.height_px, f.bit_depth), (256, 256, 16));
        n += 1;
    }
    assert_eq!(n, 20);
    let csv = std::fs::read_to_string(dir.path("g.csv")).expect("csv");
    let column = |i: usize| -> Vec<f64> {
        csv.lines()
            .skip(1)
            .map(|l| l.split(',').nth(i).unwrap().parse().unwrap())
            .collect()
    };
    let (times, stamps) = (column(2), column(3));
    assert_eq!(times.len(), 20);
    assert!(times.windows(2).all(|w| w[1] > w[0]), "{times:?}");
    let mut dt: Vec<f64> = stamps.windows(2).map(|w| (w[1] - w[0]) * 1e-9).collect();
    dt.sort_by(f64::total_cmp);
    // 50 frames/s; a machine busy with other work delays some frames (the server runs in
    // real time), so the median may run a little long, never short.
    assert!((0.018..0.026).contains(&dt[dt.len() / 2]), "{dt:?}");
    assert!(server.counters().frames() >= 20);
    assert_eq!(server.counters().failed(), 0);
    drop(server);
    sim.shutdown();
}

/// A frame rate the camera accepts as a setting but cannot keep: 40 frames/s asked of
/// a 2048 x 2048 Mono16 sensor, which the served camera exposes 10-20 times a second on
/// this machine, as fast as it renders and then sends 5600 packets (how fast that is
/// depends on the machine, so the test asks only that it falls short of the asked rate
/// by more than `grab`'s 10 % margin). `grab` measures the camera's own
/// rate from its exposures and says so, beside the frames it did get.
#[test]
fn grab_says_when_the_camera_cannot_keep_the_asked_rate() {
    let _one = one_at_a_time();
    let sim = SimSession::spawn(SimConfig::default()).expect("rig");
    let server = GigeServer::start(
        sim.rig().clock(),
        GigeConfig {
            scene: zfocus::sim::Scene::by_name("platform-a").expect("scene"),
            object: still(),
            seed: 3,
            interface: "127.0.0.1".into(),
            serial: "BIG1".into(),
            sensor_px: Some((2048, 2048)),
        },
    )
    .expect("the camera serves on loopback");
    let dir = Scratch::new("gige-big");
    let camera = format!("gige:{}", server.id());
    let out = dir.path("b.tif");
    let args = [
        "camera",
        "grab",
        "--camera",
        &camera,
        "--count",
        "6",
        "--fps",
        "40",
        "--pixel-format",
        "Mono16",
        "--out",
        &out,
    ];
    let o = zfocus(&args);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("asked for 40 frames/s and the camera exposed"),
        "{}",
        stderr(&o)
    );
    let o = zfocus(&[&args[..], &["--json", "--force"]].concat());
    let g = one_json_object(&o);
    assert_eq!(g["rate_not_reached"], true, "{g}");
    let got = g["camera_frames_per_s"].as_f64().unwrap();
    assert!(got > 0.0 && got < 0.9 * 40.0, "{g}");
    assert_eq!(g["frames"], 6, "{g}");
    drop(server);
    sim.shutdown();
}

#[test]
fn settings_the_camera_cannot_take_are_refused_before_acquisition() {
    let _one = one_at_a_time();
    let (sim, server) = served("REFUSE1", still());
    let camera = format!("gige:{}", server.id());
    let dir = Scratch::new("gige-refuse");
    let out = dir.path("r.tif");
    for (extra, want) in [
        (
            vec!["--pixel-format", "Mono12p"],
            "the camera does not offer pixel format Mono12p; it offers",
        ),
        (
            vec!["--fps", "5000"],
            "--fps 5000: the camera takes 0.1..=1000",
        ),
        (
            vec!["--exposure-us", "5"],
            "--exposure-us 5: the camera takes 10..=10000000",
        ),
        (
            vec!["--camera-roi", "100,100,200,200"],
            "does not fit the 256x256 sensor",
        ),
        (vec!["--trigger", "Line7"], "no trigger source \"Line7\""),
    ] {
        let mut args = vec![
            "camera", "grab", "--camera", &camera, "--count", "2", "--out", &out,
        ];
        args.extend(extra.iter().copied());
        let o = zfocus(&args);
        assert_eq!(o.status.code(), Some(1), "{extra:?}: {}", stderr(&o));
        assert!(stderr(&o).contains(want), "{extra:?}: {}", stderr(&o));
        assert!(
            !std::path::Path::new(&out).exists(),
            "{extra:?} left a file"
        );
    }
    let o = zfocus(&["camera", "info", "--camera", "gige:NOPE"]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stderr(&o).contains("no camera \"NOPE\"; found"),
        "{}",
        stderr(&o)
    );
    let o = zfocus(&["camera", "info", "--camera", "usb"]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    drop(server);
    sim.shutdown();
}

#[test]
fn a_camera_that_goes_away_ends_the_capture_with_a_typed_error() {
    let _one = one_at_a_time();
    let (sim, server) = served("GONE1", still());
    let mut cam = GenicamCamera::open(
        Some(server.id()),
        &GenicamSettings {
            frame_rate: Some(50.0),
            pixel_format: Some(PixelFormat::Mono8),
            ..GenicamSettings::default()
        },
    )
    .expect("open");
    for _ in 0..5 {
        cam.grab().expect("a frame while the camera is there");
    }
    drop(server);
    let t = Instant::now();
    let e = loop {
        match cam.grab() {
            // Frames already on their way may still arrive.
            Ok(_) if t.elapsed() < Duration::from_secs(1) => continue,
            Ok(_) => panic!("frames keep coming from a camera that is gone"),
            Err(e) => break e,
        }
    };
    assert!(
        matches!(e, CaptureError::Stalled { .. } | CaptureError::Lost { .. }),
        "{e:?}"
    );
    let msg = e.to_string();
    assert!(msg.contains("Aravis-Fake-GONE1"), "{msg}");
    assert!(
        t.elapsed() < Duration::from_secs(6),
        "took {:?}",
        t.elapsed()
    );
    sim.shutdown();
}

#[test]
fn lost_packets_give_incomplete_frames_and_then_a_named_error() {
    let _one = one_at_a_time();
    let (sim, server) = served("LOSS1", still());
    let mut cam = GenicamCamera::open(
        Some(server.id()),
        &GenicamSettings {
            frame_rate: Some(50.0),
            pixel_format: Some(PixelFormat::Mono8),
            ..GenicamSettings::default()
        },
    )
    .expect("open");
    cam.grab().expect("a frame before the losses");
    // Half the packets lost: a 64 kB frame in ~45 packets never arrives whole.
    server.set_packet_loss(0.5);
    let e = loop {
        match cam.grab() {
            Ok(_) => continue, // frames sent before the change
            Err(e) => break e,
        }
    };
    match &e {
        CaptureError::Incomplete { frames, .. } => assert_eq!(*frames, 4),
        other => panic!("expected incomplete frames, got {other:?}"),
    }
    assert!(e.to_string().contains("packets are being lost"), "{e}");
    assert!(cam.counters().incomplete >= 4, "{:?}", cam.counters());
    server.set_packet_loss(0.0);
    drop(cam);
    drop(server);
    sim.shutdown();
}

/// The two-process rig: `zfocus track --port PTY --camera gige --lock` in another
/// process, joined to the rig only by the pty and the GigE Vision stream; the object
/// moves 0.5 um / 5 s (as the target). The lock's true residual, from the rig's
/// own truth sampled beside the run, is within the target (0.05 um); no frame is lost
/// or incomplete; the lock never lets go.
#[test]
fn track_locks_on_the_two_process_rig() {
    let _one = one_at_a_time();
    let object = Trajectory::sine(0.0, 0.5, 5.0).expect("sine");
    let (sim, server) = served("TRACK1", object.clone());
    let rig = sim.rig();
    let model = track_model_file().to_str().unwrap().to_owned();
    let camera = format!("gige:{}", server.id());
    let child = track_with_lock(rig.port_path(), &camera, &model, "8");
    // The referee: the object's true defocus, sampled while the run goes on.
    let mut samples = Vec::new();
    let t0 = Instant::now();
    let mut child = child;
    while child.try_wait().expect("try_wait").is_none() {
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "track still running after 60 s"
        );
        if let Ok(truth) = rig.try_truth() {
            let t_s = server.started().elapsed().as_secs_f64();
            samples.push((
                t0.elapsed().as_secs_f64(),
                truth.piezo_nm / 1000.0 + object.z_um(t_s) - 50.0,
            ));
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    let o = child.wait_with_output().expect("output");
    assert!(o.status.success(), "{}", stderr(&o));
    let v = one_json_object(&o);
    assert_eq!(v["frames"], 400, "{v}");
    // The clock mapping was renewed about once a second of the run's wall time (8 s on
    // a quiet machine, longer when it is busy), 4 exchanges each.
    let renewed = v["clock_exchanges_during_run"].as_u64().unwrap() as f64;
    let wall_s = v["wall_s"].as_f64().unwrap();
    assert!(
        (3.0 * wall_s - 4.0..=5.0 * wall_s + 4.0).contains(&renewed),
        "{renewed} exchanges in {wall_s} s: {v}"
    );
    assert_eq!(v["lock_losses"], 0, "{v}");
    assert_eq!(v["stream"]["incomplete"], 0, "{v}");
    assert_eq!(v["stream"]["missed"], 0, "{v}");
    let estimated = v["lock_estimated_rms_residual_um"]
        .as_f64()
        .expect("locked");
    assert!(estimated < 0.05, "{v}");
    // The true residual after the first second (acquisition), while the run went on
    // (the last samples, after it released the lock, are left out).
    // The loop ran for the last `wall_s` before the process ended; the lock locks in a
    // few frames: 0.5 s in, to the end less 0.3 s of wind-down.
    let run_s = v["wall_s"].as_f64().unwrap();
    let end_s = samples.last().map_or(0.0, |s| s.0);
    let during: Vec<f64> = samples
        .iter()
        .filter(|(t, _)| *t > end_s - run_s + 0.5 && *t < end_s - 0.3)
        .map(|(_, d)| *d)
        .collect();
    assert!(during.len() > 200, "{} samples", during.len());
    let rms = (during.iter().map(|d| d * d).sum::<f64>() / during.len() as f64).sqrt();
    assert!(
        rms <= 0.05,
        "true RMS residual {rms:.4} um over {} samples",
        during.len()
    );
    drop(server);
    sim.shutdown();
}

/// `serve --port PTY --camera gige:ID --model M`: the service on the two-process rig. The
/// telemetry has every frame with no truth (nothing is simulated on this side), the
/// lock engaged through the API locks, and the rig's own truth agrees while it holds;
/// refusals move nothing; SIGTERM releases the lock and stops.
#[test]
fn serve_locks_the_two_process_rig_through_the_api() {
    use serde_json::json;
    let _one = one_at_a_time();
    let (sim, server) = served("SERVE1", still());
    let rig = sim.rig();
    let model = track_model_file().to_str().unwrap().to_owned();
    let camera = format!("gige:{}", server.id());
    for (extra, why) in [
        (vec!["--start-um", "1"], "simulated rig"),
        (vec!["--scene", "pipette"], "zfocus servo --port"),
    ] {
        let mut args = vec!["serve", "--port", rig.port_path(), "--camera", &camera];
        args.extend(["--model", &model]);
        args.extend(extra.iter().copied());
        let o = zfocus(&args);
        assert_eq!(o.status.code(), Some(2), "{extra:?}");
        assert!(stderr(&o).contains(why), "{extra:?}: {}", stderr(&o));
    }
    let o = zfocus(&["serve", "--port", rig.port_path(), "--camera", &camera]);
    assert!(stderr(&o).contains("--model FILE"), "{}", stderr(&o));

    let svc = crate::serve::Service::spawn(&[
        "--port",
        rig.port_path(),
        "--camera",
        &camera,
        "--model",
        &model,
        "--listen",
        "127.0.0.1:0",
    ]);
    let (_, info) = svc.get("/api/info");
    assert_eq!(info["sim"], false, "{info}");
    assert_eq!(info["camera"], camera.as_str(), "{info}");
    let mut ws = svc.telemetry("");
    let frames = crate::serve::frames_until(&mut ws, 20, |_| false);
    let indices: Vec<u64> = frames
        .iter()
        .map(|f| f["frame"].as_u64().unwrap())
        .collect();
    assert!(
        indices.windows(2).all(|w| w[1] == w[0] + 1),
        "a frame was skipped: {indices:?}"
    );
    for f in &frames {
        assert!(f["truth_um"].is_null(), "truth on a live rig: {f}");
        assert!(f["raw_um"].as_f64().is_some_and(|r| r.abs() < 0.3), "{f}");
    }
    let (_, c) = svc.post("/api/control", None, json!({"name": "live test"}));
    let key = c["control"].as_str().expect("a key").to_owned();
    let k = Some(key.as_str());
    let (code, e) = svc.post("/api/move", k, json!({"axis": "piezo", "to_um": 500.0}));
    assert_eq!(code, 422, "{e}");
    let (code, s) = svc.post("/api/lock", k, json!({"on": true, "target_um": 0.0}));
    assert_eq!(code, 200, "{s}");
    let seen = crate::serve::frames_until(&mut ws, 150, |f| f["lock"] == "Locked");
    assert_eq!(
        seen.last().unwrap()["lock"],
        "Locked",
        "not locked in {} frames",
        seen.len()
    );
    // While it holds: the fused residual from the telemetry, the true one from the rig.
    let mut truths = Vec::new();
    for f in crate::serve::frames_until(&mut ws, 50, |_| false) {
        assert_eq!(f["lock"], "Locked", "{f}");
        assert!(f["residual_um"].as_f64().unwrap().abs() < 0.05, "{f}");
        if let Ok(t) = rig.try_truth() {
            truths.push(t.piezo_nm / 1000.0 - 50.0);
        }
    }
    assert!(truths.len() >= 40, "{} truth samples", truths.len());
    let rms = (truths.iter().map(|d| d * d).sum::<f64>() / truths.len() as f64).sqrt();
    assert!(rms <= 0.05, "true RMS defocus {rms:.4} um under the lock");
    let (_, status) = svc.get("/api/status");
    assert_eq!(status["lock"], "Locked", "{status}");
    drop(ws);
    let (exit, log) = svc.terminate();
    assert_eq!(exit, Some(143), "{log}");
    assert!(log.contains("focus lock released"), "{log}");
    assert!(!log.contains("FrameFailed"), "a frame failed: {log}");
    drop(server);
    sim.shutdown();
}

/// `calibrate --port PTY --camera gige`: a sweep about the piezo's present position with
/// the live camera, labelled with the controller's settled positions, fits a model that
/// sees the served optics, and leaves the piezo where it found it.
#[test]
fn calibrate_sweeps_the_piezo_through_the_live_camera() {
    let _one = one_at_a_time();
    let (sim, server) = served("CAL1", still());
    let rig = sim.rig();
    let dir = Scratch::new("gige-cal");
    let model = dir.path("m.json");
    let camera = format!("gige:{}", server.id());
    let o = zfocus(&[
        "calibrate",
        "--port",
        rig.port_path(),
        "--camera",
        &camera,
        "--fps",
        "100",
        "--z-from-um",
        "-1",
        "--z-to-um",
        "1",
        "--step-um",
        "0.05",
        "--out",
        &model,
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v = one_json_object(&o);
    assert_eq!(v["fit"]["samples"], 41, "{v}");
    let cv = v["fit"]["cv_rmse_um"].as_f64().unwrap();
    assert!(cv < 0.1, "cross-validated RMSE {cv} um");
    let file: Value = serde_json::from_str(&std::fs::read_to_string(&model).unwrap()).unwrap();
    let z = file["gp"]["training"]["targets"].as_array().unwrap();
    for (i, t) in z.iter().enumerate() {
        let want = -1.0 + 0.05 * i as f64;
        assert!((t.as_f64().unwrap() - want).abs() < 0.005, "step {i}: {t}");
    }
    let piezo_um = rig.truth().piezo_nm / 1000.0;
    assert!(
        (piezo_um - 50.0).abs() < 0.01,
        "the piezo was left at {piezo_um} um"
    );
    // Settings the camera cannot take stop the command before anything moves.
    let o = zfocus(&[
        "calibrate",
        "--port",
        rig.port_path(),
        "--camera",
        &camera,
        "--pixel-format",
        "Mono12",
        "--out",
        &dir.path("n.json"),
    ]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("does not offer pixel format Mono12"),
        "{}",
        stderr(&o)
    );
    drop(server);
    sim.shutdown();
}

/// The camera goes away in the middle of `track --port --lock`: the run ends with the
/// cause named and exit 1, the lock released and the piezo at rest (nothing keeps
/// moving on measurements that no longer come).
/// Stops serving the camera under a running `track` (`child`): the run must end within
/// 15 s, exit 1, and say why; returns its error.
fn pull_the_camera(server: GigeServer, mut child: std::process::Child) -> String {
    drop(server);
    let t_lost = Instant::now();
    while child.try_wait().expect("try_wait").is_none() {
        assert!(
            t_lost.elapsed() < Duration::from_secs(15),
            "track still running 15 s after the camera went away"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    let o = child.wait_with_output().expect("output");
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    one_json_object(&o)["error"].as_str().unwrap().to_owned()
}

#[test]
fn a_camera_lost_mid_track_ends_the_run_and_releases_the_lock() {
    let _one = one_at_a_time();
    let object = Trajectory::sine(0.0, 0.5, 5.0).expect("sine");
    let (sim, server) = served("LOST1", object);
    let rig = sim.rig();
    let model = track_model_file().to_str().unwrap().to_owned();
    let camera = format!("gige:{}", server.id());
    let mut child = track_with_lock(rig.port_path(), &camera, &model, "30");
    // Wait until the lock holds, then pull the camera.
    let t0 = Instant::now();
    loop {
        let phase = rig.focus_state().expect("focus state").lock;
        if phase == zfocus_protocol::LockPhase::Locked {
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "the lock never locked"
        );
        assert!(
            child.try_wait().expect("try_wait").is_none(),
            "track ended early"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    std::thread::sleep(Duration::from_millis(500));
    let e = pull_the_camera(server, child);
    assert!(e.contains("Aravis-Fake-LOST1"), "{e}");
    assert!(
        e.contains("no frame within") || e.contains("went away"),
        "{e}"
    );
    let phase = rig.focus_state().expect("focus state").lock;
    assert_eq!(phase, zfocus_protocol::LockPhase::Idle, "{e}");
    let piezo =
        rig.controller_status().expect("status").axes[zfocus::Axis::Piezo.index()].expect("piezo");
    assert!(!piezo.moving, "{piezo:?}");
    sim.shutdown();
}

/// Issue 22: the camera lost mid-track on a PI piezo controller (no zfocus controller,
/// no watchdog): the host's lock is released and the piezo stopped (`HLT`) before the
/// run ends, and the error says so.
#[test]
fn a_camera_lost_mid_track_on_a_pi_stops_the_piezo_before_exit() {
    let _one = one_at_a_time();
    let pi = zfocus_hil_sim::SimRig::emulate_kind(
        SimConfig::default(),
        zfocus_hil_sim::emulate::DeviceKind::PiE709,
    )
    .expect("emulator");
    let server = platform_camera(&pi, "LOST2", Trajectory::sine(0.0, 0.5, 5.0).expect("sine"));
    let model = track_model_file().to_str().unwrap().to_owned();
    let camera = format!("gige:{}", server.id());
    let spec = format!("pi-gcs:{}", pi.port_path());
    let o = zfocus(&[
        "stage", "--piezo", &spec, "move", "--axis", "piezo", "--to-um", "50",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let mut child = track_with_lock(&spec, &camera, &model, "30");
    // The lock runs in the host: wait until it has held the object for a while.
    let t0 = Instant::now();
    while (pi.truth().piezo_nm - 50_000.0).abs() > 600.0 || t0.elapsed() < Duration::from_secs(2) {
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "the piezo never came to the object"
        );
        assert!(
            child.try_wait().expect("try_wait").is_none(),
            "track ended early"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    let e = pull_the_camera(server, child);
    assert!(e.contains("Aravis-Fake-LOST2"), "{e}");
    assert!(
        e.contains("focus lock released, stop of piezo acknowledged"),
        "{e}"
    );
    // Nothing moves the piezo any more: the object still swings, the piezo does not.
    let a = pi.truth().piezo_nm;
    std::thread::sleep(Duration::from_millis(500));
    assert_eq!(pi.truth().piezo_nm.round(), a.round(), "{e}");
}

/// A model calibrated on 8-bit frames is refused for a camera set to Mono16 (its focus
/// measures would be 65 000 times what the model saw, and the GPR would answer its
/// prior mean with confidence), before anything moves.
#[test]
fn track_refuses_a_model_of_another_bit_depth() {
    let _one = one_at_a_time();
    let (sim, server) = served("BITS1", still());
    let rig = sim.rig();
    let model = track_model_file().to_str().unwrap().to_owned();
    let camera = format!("gige:{}", server.id());
    let before = rig.truth().piezo_nm;
    let o = zfocus(&[
        "track",
        "--port",
        rig.port_path(),
        "--camera",
        &camera,
        "--model",
        &model,
        "--pixel-format",
        "Mono16",
        "--duration-s",
        "2",
        "--lock",
        "--json",
    ]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    let e = one_json_object(&o)["error"].as_str().unwrap().to_owned();
    assert!(
        e.contains("calibrated on 8-bit frames and the camera delivers 16-bit ones (Mono16)"),
        "{e}"
    );
    assert_eq!(
        rig.focus_state().unwrap().lock,
        zfocus_protocol::LockPhase::Idle
    );
    assert!((rig.truth().piezo_nm - before).abs() < 5.0);
    drop(server);
    sim.shutdown();
}

/// `autofocus --port PTY --camera gige --model M`: single-shot and the lock bring a
/// still object 1.5-2 um off focus into focus through the live camera, starting where
/// the piezo is; the true defocus is not the host's to know (reported as unknown), and
/// the rig's own truth says where it ended. Runs the simulated rig cannot express
/// (--start-um, --bench) are refused before anything moves.
#[test]
fn autofocus_focuses_through_the_live_camera_from_where_the_piezo_is() {
    let _one = one_at_a_time();
    let (sim, server) = served("AF1", still());
    let rig = sim.rig();
    let model = track_model_file().to_str().unwrap().to_owned();
    let camera = format!("gige:{}", server.id());
    for (strategy, start_um, trigger) in [
        ("single-shot", 51.5, None),
        ("lock", 48.0, None),
        // The host triggers each frame after the piezo settled.
        ("single-shot", 48.8, Some("Software")),
    ] {
        {
            use zfocus::Stage as _;
            let mut stage = sim.stage().expect("stage");
            stage.move_to(zfocus::Axis::Piezo, start_um).expect("move");
            stage
                .wait_settled(zfocus::AxisSelect::One(zfocus::Axis::Piezo), 5.0)
                .expect("settle");
        }
        let mut args = vec![
            "autofocus",
            "--port",
            rig.port_path(),
            "--camera",
            &camera,
            "--model",
            &model,
            "--strategy",
            strategy,
            "--json",
        ];
        if let Some(t) = trigger {
            args.extend(["--trigger", t]);
        }
        let o = zfocus(&args);
        assert!(o.status.success(), "{strategy}: {}", stderr(&o));
        let v = one_json_object(&o);
        let out = &v["outcome"];
        assert_eq!(out["converged"], true, "{strategy}: {v}");
        assert!(out["final_defocus_um"].is_null(), "{strategy}: {v}");
        assert!(v["rig"].as_str().unwrap().contains(&camera), "{v}");
        assert!(
            (out["start_um"].as_f64().unwrap() - start_um).abs() < 1e-3,
            "{v}"
        );
        let est = out["final_estimate_um"].as_f64().unwrap();
        assert!(est.abs() <= 0.05, "{strategy}: estimate {est}");
        let piezo_um = rig.truth().piezo_nm / 1000.0;
        assert!(
            (piezo_um - 50.0).abs() <= 0.1,
            "{strategy} from {start_um} um ended with the piezo at {piezo_um} um (focus 50): {v}"
        );
        assert_eq!(
            rig.focus_state().unwrap().lock,
            zfocus_protocol::LockPhase::Idle,
            "{strategy} left the lock engaged"
        );
    }
    let before = rig.truth().piezo_nm;
    for (extra, says) in [
        (
            &["--start-um", "2"][..],
            "--start-um places the simulated object",
        ),
        (&["--bench"][..], "--bench scores every strategy"),
    ] {
        let mut args = vec![
            "autofocus",
            "--port",
            rig.port_path(),
            "--camera",
            &camera,
            "--model",
            &model,
            "--strategy",
            "brent",
        ];
        args.extend_from_slice(extra);
        let o = zfocus(&args);
        assert_eq!(o.status.code(), Some(2), "{extra:?}: {}", stderr(&o));
        assert!(stderr(&o).contains(says), "{extra:?}: {}", stderr(&o));
    }
    let o = zfocus(&[
        "autofocus",
        "--port",
        rig.port_path(),
        "--camera",
        &camera,
        "--strategy",
        "lock",
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("needs --model FILE"), "{}", stderr(&o));
    assert_eq!(
        rig.truth().piezo_nm,
        before,
        "a refused run moved the piezo"
    );
    drop(server);
    sim.shutdown();
}

/// Issue 22: `autofocus --piezo pi-gcs:PTY --camera gige --model M` on the emulated PI
/// E-709 (its camera served from the emulator's plant): single-shot and the lock, the
/// lock's filter and controller running in the host, bring the object into focus.
#[test]
fn autofocus_runs_on_an_emulated_pi_controller_through_the_live_camera() {
    use zfocus::composite::{DeviceSpec, VendorKind};
    use zfocus_hil_sim::emulate::DeviceKind;
    let _one = one_at_a_time();
    let pi = zfocus_hil_sim::SimRig::emulate_kind(SimConfig::default(), DeviceKind::PiE709)
        .expect("emulator");
    let server = platform_camera(&pi, "PI1", still());
    let model = track_model_file().to_str().unwrap().to_owned();
    let camera = format!("gige:{}", server.id());
    let spec = format!("pi-gcs:{}", pi.port_path());
    // The piezo at `um`, through a driver of its own, on the wall clock.
    let place = |pi: &zfocus_hil_sim::SimRig, um: f64| {
        let mut d = DeviceSpec {
            kind: VendorKind::PiGcs,
            path: pi.port_path().to_owned(),
        }
        .open(Box::new(zfocus::clock::WallClock::default()))
        .expect("driver");
        d.stage.move_to(zfocus::Axis::Piezo, um).expect("move");
        d.stage
            .wait_settled(zfocus::AxisSelect::One(zfocus::Axis::Piezo), 5.0)
            .expect("settle");
    };
    for (strategy, start_um) in [("single-shot", 51.5), ("lock", 48.0)] {
        place(&pi, start_um);
        let o = zfocus(&[
            "autofocus",
            "--piezo",
            &spec,
            "--camera",
            &camera,
            "--model",
            &model,
            "--strategy",
            strategy,
            "--json",
        ]);
        assert!(o.status.success(), "{strategy}: {}", stderr(&o));
        let v = one_json_object(&o);
        assert_eq!(v["outcome"]["converged"], true, "{strategy}: {v}");
        let rig_text = v["rig"].as_str().unwrap();
        assert!(rig_text.contains("filter and lock in the host"), "{v}");
        let piezo_um = pi.truth().piezo_nm / 1000.0;
        assert!(
            (piezo_um - 50.0).abs() <= 0.1,
            "{strategy} from {start_um} um ended with the piezo at {piezo_um} um: {v}"
        );
    }
    // `track --piezo ... --lock`: the host's lock holds the still object from 1.5 um off.
    place(&pi, 51.5);
    let o = zfocus(&[
        "track",
        "--piezo",
        &spec,
        "--camera",
        &camera,
        "--model",
        &model,
        "--fps",
        "50",
        "--duration-s",
        "2",
        "--lock",
        "--json",
    ]);
    assert!(o.status.success(), "track: {}", stderr(&o));
    let v = one_json_object(&o);
    assert_eq!(v["loop"], "host", "{v}");
    assert_eq!(v["lock_losses"], 0, "{v}");
    // Locked within the run; the estimate's residual as on the zfocus rig's test.
    assert!(v["frames_to_lock"].as_u64().is_some_and(|f| f < 100), "{v}");
    let estimated = v["lock_estimated_rms_residual_um"]
        .as_f64()
        .expect("locked");
    assert!(estimated < 0.05, "{v}");
    let piezo_um = pi.truth().piezo_nm / 1000.0;
    assert!(
        (piezo_um - 50.0).abs() <= 0.1,
        "track ended with the piezo at {piezo_um}: {v}"
    );
    // The manipulator alone drives no focus: refused before anything moves.
    let before = pi.truth().piezo_nm;
    let o = zfocus(&[
        "autofocus",
        "--manipulator",
        "mp285:/dev/null",
        "--camera",
        &camera,
        "--model",
        &model,
        "--strategy",
        "single-shot",
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("--piezo pi-gcs:PATH is needed"),
        "{}",
        stderr(&o)
    );
    assert_eq!(pi.truth().piezo_nm, before);
    drop(server);
}

/// `rig`'s pipette camera (on the manipulator) served on loopback as
/// `Aravis-Fake-<serial>`.
fn pipette_camera(rig: &zfocus_hil_sim::SimRig, serial: &str) -> GigeServer {
    GigeServer::start(
        rig.clock(),
        GigeConfig {
            scene: zfocus::sim::Scene::by_name("pipette").expect("scene"),
            object: still(),
            seed: 5,
            interface: "127.0.0.1".into(),
            serial: serial.into(),
            sensor_px: None,
        },
    )
    .expect("the camera serves on loopback")
}

/// `zfocus servo RIG --floor-um 12350 --roi-offset-um -14.7 --json` (`rig_args` name the
/// rig and the camera): the run reaches focus, reports the true defocus as unknown, and
/// leaves `rig`'s tip within 5 um of focus, never below the floor. Returns the JSON.
fn servo_reaches_focus(rig_args: &[&str], rig: &zfocus_hil_sim::SimRig) -> serde_json::Value {
    let mut args = vec!["servo"];
    args.extend_from_slice(rig_args);
    args.extend_from_slice(&["--floor-um", "12350", "--roi-offset-um", "-14.7", "--json"]);
    let o = zfocus(&args);
    assert!(o.status.success(), "{}", stderr(&o));
    let v = one_json_object(&o);
    let out = &v["outcome"];
    assert_eq!(out["converged"], true, "{v}");
    assert!(out["final_defocus_um"].is_null(), "{v}");
    let tip_um = rig.truth().manipulator_nm / 1000.0 - 12_500.0;
    assert!(
        tip_um.abs() <= 5.0,
        "the tip ended {tip_um:+.2} um from focus: {v}"
    );
    assert!(out["lowest_um"].as_f64().unwrap() >= 12_350.0, "{v}");
    v
}

/// `servo --port PTY --camera gige`: the pipette served on the manipulator, the tip
/// 80 um above focus; the servo brings it within 5 um of focus through the live camera,
/// starting where the manipulator is, and reports the true defocus as unknown. Without
/// --floor-um or with `--roi-offset-um auto` it is refused before anything moves.
#[test]
fn servo_brings_the_served_pipette_into_focus_from_where_the_manipulator_is() {
    let _one = one_at_a_time();
    let sim = SimSession::spawn(SimConfig::default()).expect("rig");
    let rig = sim.rig();
    {
        use zfocus::Stage as _;
        let mut stage = sim.stage().expect("stage");
        stage
            .move_to(zfocus::Axis::Manipulator, 12_580.0)
            .expect("move");
        stage
            .wait_settled(zfocus::AxisSelect::One(zfocus::Axis::Manipulator), 5.0)
            .expect("settle");
    }
    let server = pipette_camera(rig, "SERVO1");
    let camera = format!("gige:{}", server.id());
    let before = rig.truth().manipulator_nm;
    for (extra, says) in [
        (&["--roi-offset-um", "-14.7"][..], "needs --floor-um Z"),
        (&["--floor-um", "12350"][..], "needs --roi-offset-um UM"),
    ] {
        let mut args = vec!["servo", "--port", rig.port_path(), "--camera", &camera];
        args.extend_from_slice(extra);
        let o = zfocus(&args);
        assert_eq!(o.status.code(), Some(2), "{extra:?}: {}", stderr(&o));
        assert!(stderr(&o).contains(says), "{extra:?}: {}", stderr(&o));
    }
    assert_eq!(rig.truth().manipulator_nm, before, "a refused run moved");
    let v = servo_reaches_focus(&["--port", rig.port_path(), "--camera", &camera], rig);
    assert!(
        (v["outcome"]["start_um"].as_f64().unwrap() - 12_580.0).abs() < 0.1,
        "{v}"
    );
    drop(server);
    sim.shutdown();
}

/// Issue 22: the pipette servo on a Sutter MP-285 (emulated at 9600 baud, beside a PI
/// piezo controller on the same plant), the rig named in a rig file: the servo reaches
/// focus through the live camera, moving only the manipulator.
#[test]
fn servo_runs_on_an_emulated_mp285_named_in_a_rig_file() {
    use zfocus::Stage as _;
    use zfocus_hil_sim::emulate::DeviceKind;
    let _one = one_at_a_time();
    let sim = zfocus::sim::EmulatedSession::spawn(
        SimConfig::default(),
        &[DeviceKind::PiE709, DeviceKind::Mp285],
    )
    .expect("emulators");
    {
        let mut stage = sim.stage().expect("stage");
        stage
            .set_speed(zfocus::Axis::Manipulator, 6_000.0)
            .expect("speed");
        stage
            .move_to(zfocus::Axis::Manipulator, 12_580.0)
            .expect("move");
        stage
            .wait_settled(zfocus::AxisSelect::One(zfocus::Axis::Manipulator), 20.0)
            .expect("settle");
    }
    let rig = sim.rig();
    let server = pipette_camera(rig, "SERVO2");
    let specs = sim.specs();
    let dir = Scratch::new("servo-mp285");
    let file = dir.path("rig.toml");
    std::fs::write(
        &file,
        format!(
            "piezo = \"{}\"\nmanipulator = \"{}\"\ncamera = \"gige:{}\"\n",
            specs[0],
            specs[1],
            server.id()
        ),
    )
    .expect("rig file");
    let piezo_before = rig.truth().piezo_nm;
    let v = servo_reaches_focus(&["--rig", &file], rig);
    let on = v["rig"].as_str().unwrap();
    assert!(
        on.contains("mp285:") && on.contains("the loop runs in the host"),
        "{v}"
    );
    assert_eq!(rig.truth().piezo_nm, piezo_before, "the piezo moved");
    // --piezo on the command line is refused by name.
    let o = zfocus(&["servo", "--rig", &file, "--piezo", &specs[0].to_string()]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("drop --piezo"), "{}", stderr(&o));
    drop(server);
}

/// `--trigger Software`: the host triggers each frame itself. Frames come only when
/// asked for, each exposed after the call that asked (none skipped as stale, however
/// long the host waited between calls), and the focus measured is the piezo's present
/// position, with the camera's own free-running stream switched off.
#[test]
fn a_software_triggered_camera_exposes_each_frame_after_it_is_asked() {
    use zfocus::camera::genicam::host_now_ns;
    use zfocus::camera::Camera as _;
    let _one = one_at_a_time();
    let (sim, server) = served("TRIG1", still());
    let mut cam = GenicamCamera::open(
        Some(server.id()),
        &GenicamSettings {
            trigger: Some("Software".into()),
            pixel_format: Some(PixelFormat::Mono8),
            ..GenicamSettings::default()
        },
    )
    .expect("open");
    let served_before = server.counters().frames();
    let mut exposed = Vec::new();
    for i in 0..8 {
        // Long pauses between frames: a free-running camera would have sent 5-10 frames
        // in each at its 25 frames/s.
        std::thread::sleep(Duration::from_millis(if i % 2 == 0 { 300 } else { 20 }));
        let asked = host_now_ns();
        let g = cam.grab().expect("a triggered frame");
        assert!(
            g.exposure_ns >= asked,
            "frame {i} exposed {} ns before it was asked for",
            asked - g.exposure_ns
        );
        exposed.push(g.exposure_ns);
        let f = cam.capture().expect("capture");
        assert_eq!(f.width_px, 256);
    }
    let c = cam.counters();
    assert_eq!(c.complete, 16, "{c:?}");
    assert_eq!(c.skipped, 0, "{c:?}");
    // The camera rendered only what was asked (a frame in flight at most).
    let served = server.counters().frames() - served_before;
    assert!(
        (16..=17).contains(&served),
        "{served} frames served for 16 triggers"
    );
    // A source the camera lacks is named with the ones it has.
    let e = GenicamCamera::open(
        Some(server.id()),
        &GenicamSettings {
            trigger: Some("Line3".into()),
            ..GenicamSettings::default()
        },
    )
    .expect_err("no Line3");
    assert!(e.to_string().contains("it offers Line0, Software"), "{e}");
    drop(cam);
    drop(server);
    sim.shutdown();
}
