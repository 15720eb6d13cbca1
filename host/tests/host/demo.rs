//! `zfocus demo` (issue 7) end to end on the simulated rig: the summary's figures and
//! the report folder.

use crate::support::{one_json_object, stderr, zfocus, Scratch};

#[test]
fn demo_tells_the_whole_story_and_writes_its_report() {
    let v = demo_checked("demo-test", &[]);
    assert!(v["rig"]["platform"]
        .as_str()
        .expect("rig")
        .starts_with("the zfocus controller on /dev/pts/"));
    assert_eq!(v["rig"]["servo"], "the zfocus controller");
}

#[test]
fn demo_tells_the_same_story_on_emulated_vendor_controllers() {
    // Issue 22: a PI E-709 for the platform, a Sutter MP-285 for the pipette, emulated
    // byte for byte; the same thresholds hold with the loops in the host.
    let v = demo_checked("demo-vendor", &["--emulate", "pi-e709,mp285"]);
    let platform = v["rig"]["platform"].as_str().expect("rig");
    assert!(
        platform.starts_with("an emulated pi-e709 (piezo pi-gcs:/dev/pts/")
            && platform.ends_with("; filter and lock in the host)"),
        "{platform}"
    );
    assert_eq!(
        v["rig"]["servo"],
        "an emulated mp285 (the servo in the host)"
    );
    let out = zfocus(&[
        "demo",
        "--emulate",
        "mp285,mpc200",
        "--out",
        "/nonexistent/x",
    ]);
    assert_eq!(out.status.code(), Some(2));
    assert!(
        stderr(&out).contains("would both drive the manipulator"),
        "{}",
        stderr(&out)
    );
}

/// Runs the demo with `extra` arguments into a fresh folder under `name`, checks its
/// figures and its report, and returns its summary.
fn demo_checked(name: &str, extra: &[&str]) -> serde_json::Value {
    // The demo makes its --out folder itself.
    let scratch = Scratch::new(name);
    let dir = scratch.join("report");
    let model =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/pipette-depth.onnx");
    let mut args = vec![
        "demo",
        "--out",
        dir.to_str().expect("utf-8 path"),
        "--model",
        model.to_str().expect("utf-8 path"),
        "--backend",
        "tract",
        "--json",
    ];
    args.extend_from_slice(extra);
    let out = zfocus(&args);
    assert!(out.status.success(), "{}", stderr(&out));
    let v = one_json_object(&out);
    let af = v["autofocus"].as_array().expect("autofocus runs");
    let by = |name: &str| {
        af.iter()
            .find(|o| o["strategy"] == name)
            .unwrap_or_else(|| panic!("no {name} in {v}"))
    };
    let (single, zstack) = (by("single-shot"), by("zstack"));
    assert!(by("brent")["frames"].as_u64().is_some());
    let d = |o: &serde_json::Value| o["final_defocus_um"].as_f64().expect("number").abs();
    assert!(d(single) <= 0.1, "{v}");
    assert!(single["frames"].as_u64().expect("count") <= 3, "{v}");
    let ratio = zstack["frames"].as_f64().expect("n") / single["frames"].as_f64().expect("n");
    assert!(ratio >= 5.0, "zstack/single-shot frames {ratio}");
    assert!(d(zstack) >= d(single), "{v}");
    // The lock holds a drifting platform ten times closer than the drift itself.
    let lock = &v["lock"];
    assert_eq!(lock["frames"], 400);
    let (rms, drift) = (
        lock["true_defocus_rms_um"].as_f64().expect("number"),
        lock["drift_rms_um"].as_f64().expect("number"),
    );
    assert!(
        drift > 0.5 && rms < 0.1 * drift,
        "lock {rms} um vs drift {drift} um"
    );
    let servo = &v["servo"];
    assert_eq!(servo["converged"], true, "{v}");
    assert!(servo["frames"].as_u64().expect("count") <= 5, "{v}");
    assert!(
        servo["final_defocus_um"].as_f64().expect("number").abs() <= 5.0,
        "{v}"
    );
    assert!(servo["lowest_above_floor_um"].as_f64().expect("number") >= 0.0);
    for f in [
        "summary.json",
        "autofocus.csv",
        "autofocus.png",
        "lock.csv",
        "lock.png",
        "servo.csv",
        "servo.png",
    ] {
        let p = dir.join(f);
        let len = std::fs::metadata(&p).map(|m| m.len()).unwrap_or(0);
        assert!(len > 100, "{} is missing or empty", p.display());
    }
    let lock_csv = std::fs::read_to_string(dir.join("lock.csv")).expect("lock.csv");
    assert_eq!(lock_csv.lines().count(), 401);
    v
}

#[test]
fn demo_refuses_a_missing_model() {
    let out = zfocus(&["demo", "--model", "/nonexistent/model.onnx"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(stderr(&out).contains("no such file"), "{}", stderr(&out));
}
