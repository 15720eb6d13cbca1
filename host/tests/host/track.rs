//! `zfocus track` and `zfocus fuse` end to end: the loop frame -> focus measures ->
//! GPR -> Measurement -> the controller's filter (and lock) on the simulated rig,
//! and the same filter offline over a CSV.

use crate::support::{one_json_object as json_of, zfocus, Scratch};

#[test]
fn tracking_a_sine_the_fused_estimate_beats_the_raw_gpr() {
    let dir = Scratch::new("track");
    let trace = dir.join("trace.csv");
    let o = zfocus(&[
        "track",
        "--sim",
        "--trajectory",
        "sine",
        "--amplitude-um",
        "2",
        "--period-s",
        "5",
        "--duration-s",
        "5",
        "--fps",
        "50",
        "--out",
        trace.to_str().unwrap(),
        "--json",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stdout));
    let s = &json_of(&o)["summary"];
    assert_eq!(s["frames"], 250);
    assert_eq!(s["accepted"], 250);
    let (raw, fused) = (
        s["raw_rmse_um"].as_f64().unwrap(),
        s["fused_rmse_um"].as_f64().unwrap(),
    );
    // Issue 5: fused RMSE <= 0.1 um and <= 0.7 x the raw GPR RMSE.
    assert!(fused <= 0.1, "fused RMSE {fused} um");
    assert!(fused <= 0.7 * raw, "fused {fused} vs raw {raw}");
    let text = std::fs::read_to_string(&trace).unwrap();
    assert_eq!(text.lines().count(), 251);
    // Without the lock the piezo never moves: every frame sees it at 50 um.
    for line in text.lines().skip(1) {
        let piezo: f64 = line.split(',').nth(7).unwrap().parse().unwrap();
        assert!((piezo - 50.0).abs() < 0.001, "{line}");
    }
}

#[test]
fn the_lock_holds_a_drifting_object_in_focus_over_a_noisy_link() {
    let run = |corrupt: &str| {
        let o = zfocus(&[
            "track",
            "--sim",
            "--trajectory",
            "sine",
            "--amplitude-um",
            "0.5",
            "--period-s",
            "5",
            "--drift-um-per-s",
            "1",
            "--fps",
            "100",
            "--start-um",
            "2",
            "--duration-s",
            "4",
            "--lock",
            "--corrupt",
            corrupt,
            "--json",
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stdout));
        json_of(&o)["summary"].clone()
    };
    let clean = run("0");
    let noisy = run("0.01");
    for s in [&clean, &noisy] {
        // Issue 5: locked within 10 frames from 2 um off; residual RMS <= 0.05 um at 100 fps.
        let to_lock = s["frames_to_lock"].as_u64().unwrap();
        assert!(to_lock <= 10, "{s}");
        let rms = s["lock_rms_residual_um"].as_f64().unwrap();
        assert!(rms <= 0.05, "lock residual {rms} um: {s}");
        assert_eq!(s["lock_losses"], 0, "{s}");
    }
    assert_eq!(clean["retries"], 0);
    assert!(
        noisy["retries"].as_u64().unwrap() > 50,
        "1% corruption retried nothing: {noisy}"
    );
    let (c, n) = (
        clean["lock_rms_residual_um"].as_f64().unwrap(),
        noisy["lock_rms_residual_um"].as_f64().unwrap(),
    );
    assert!(n <= 1.5 * c, "corrupted link: {n} um vs clean {c} um");
}

#[test]
fn fuse_runs_the_controller_filter_over_a_csv() {
    let dir = Scratch::new("fuse-cli");
    let input = dir.join("m.csv");
    // A 2 um, 5 s sine at 50 frames/s with +-0.1 um of deterministic "noise".
    let mut text = String::from("frame,time_s,depth_um,sigma_um,truth_um\n");
    for i in 0..500 {
        let t = f64::from(i) / 50.0;
        let truth = 2.0 * (2.0 * std::f64::consts::PI * t / 5.0).sin();
        let noise = 0.1 * (f64::from(i) * 2.399).sin();
        text.push_str(&format!("{i},{t},{},0.1,{truth}\n", truth + noise));
    }
    std::fs::write(&input, text).unwrap();
    let out = dir.join("f.csv");
    let o = zfocus(&[
        "fuse",
        "--input",
        input.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--json",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stdout));
    let s = &json_of(&o)["summary"];
    assert_eq!(s["accepted"], 500);
    let (raw, fused) = (
        s["raw_rmse_um"].as_f64().unwrap(),
        s["fused_rmse_um"].as_f64().unwrap(),
    );
    assert!(fused < 0.7 * raw, "{s}");
    let csv = std::fs::read_to_string(&out).unwrap();
    assert!(csv.starts_with(
        "frame,time_s,raw_um,fused_um,fused_sigma_um,rate_um_per_s,status,truth_um\n"
    ));
    assert_eq!(csv.lines().count(), 501);
    // A bad tuning is a usage error; a bad file names its line.
    let o = zfocus(&[
        "fuse",
        "--input",
        input.to_str().unwrap(),
        "--process-noise",
        "-1",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    std::fs::write(&input, "time_s,depth_um,sigma_um\n0,1,0.1\n0.02,oops,0.1\n").unwrap();
    let o = zfocus(&[
        "fuse",
        "--input",
        input.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--force",
        "--json",
    ]);
    assert_eq!(o.status.code(), Some(1));
    let e = json_of(&o)["error"].as_str().unwrap().to_owned();
    assert!(e.contains("line 3") && e.contains("oops"), "{e}");
}

#[test]
fn track_refuses_what_it_cannot_do() {
    for (args, want) in [
        (vec!["track", "--json"], "add --sim"),
        // The robots are tracked since issue 6's hybrid estimator; the pipette is not.
        (
            vec!["track", "--sim", "--scene", "pipette", "--json"],
            "the pipette rides the manipulator",
        ),
        (
            vec!["track", "--sim", "--amplitude-um", "5", "--json"],
            "+-3 um",
        ),
        (
            vec!["track", "--sim", "--corrupt", "0.5", "--json"],
            "--corrupt",
        ),
    ] {
        let o = zfocus(&args);
        assert_eq!(o.status.code(), Some(2), "{args:?}");
        let e = json_of(&o)["error"].as_str().unwrap().to_owned();
        assert!(e.contains(want), "{args:?}: {e}");
    }
}
