//! `zfocus-sim serve --camera gige` (issue 19, the `genicam` build): the binary prints
//! its pty and its camera's id, and the camera it serves is a GigE Vision camera a
//! GenICam client finds and opens, its sensor the scene's frame.
#![cfg(feature = "genicam")]

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};

use aravis::prelude::*;

#[test]
fn serve_prints_the_camera_and_a_client_opens_it() {
    let mut child = Command::new(env!("CARGO_BIN_EXE_zfocus-sim"))
        .args([
            "serve",
            "--camera",
            "gige",
            "--scene",
            "platform-b",
            "--camera-serial",
            "BIN1",
            "--camera-sensor",
            "640x480",
            "--exit-on-eof",
        ])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("zfocus-sim");
    let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
    let port = lines.next().unwrap().unwrap();
    assert!(port.starts_with("port: /dev/pts/"), "{port}");
    let camera = lines.next().unwrap().unwrap();
    assert_eq!(camera, "camera: gige:Aravis-Fake-BIN1");
    let cam = aravis::Camera::new(Some("Aravis-Fake-BIN1")).expect("the camera opens");
    // A sensor larger than the scene's frame (which it repeats).
    assert_eq!(cam.sensor_size().unwrap(), (640, 480));
    assert_eq!(cam.model_name().unwrap().as_str(), "Fake");
    drop(cam);
    // A second camera on the same address is refused: a client's requests would reach
    // either device.
    let second = Command::new(env!("CARGO_BIN_EXE_zfocus-sim"))
        .args(["serve", "--camera", "gige", "--camera-serial", "BIN2"])
        .stdin(Stdio::null())
        .output()
        .unwrap();
    assert_eq!(second.status.code(), Some(1));
    let err = String::from_utf8_lossy(&second.stderr);
    assert!(
        err.contains("another GigE Vision device already serves on 127.0.0.1:3956"),
        "{err}"
    );
    drop(child.stdin.take()); // --exit-on-eof: the rig and the camera stop
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("camera Aravis-Fake-BIN1:"), "{err}");
}

#[test]
fn a_camera_kind_or_scene_it_cannot_serve_is_refused() {
    for (args, want) in [
        (vec!["--camera", "usb"], "the only camera kind is gige"),
        (
            vec!["--camera", "gige", "--scene", "robot-a"],
            "a robot's pose is not served",
        ),
        (
            vec!["--camera", "gige", "--trajectory", "zigzag"],
            "expected static, sine or triangle",
        ),
        (
            vec!["--camera", "gige", "--camera-sensor", "100x100"],
            "it must be at least the scene's 256x256 frame",
        ),
        (
            vec!["--camera", "gige", "--camera-sensor", "big"],
            "expected WIDTHxHEIGHT in pixels",
        ),
    ] {
        let out = Command::new(env!("CARGO_BIN_EXE_zfocus-sim"))
            .arg("serve")
            .args(&args)
            .stdin(Stdio::null())
            .output()
            .unwrap();
        assert_eq!(out.status.code(), Some(1), "{args:?}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(want), "{args:?}: {err}");
    }
}
