//! Issue 6: paper 1's hybrid GPR-CNN depth estimate (Fig. 5) against its halves on the
//! same simulated robot-a trajectory (Table 2's ordering, hybrid < CNN < GPR), the same
//! estimators on a recorded video (`analyze --estimator`), and the combinations that
//! are refused. Deterministic: fixed seeds, the rig's virtual clock.

use std::path::Path;

use serde_json::Value;

use super::support::{one_json_object, stderr, zfocus, Scratch};

fn robot_a() -> String {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../models/robot-a.onnx")
        .display()
        .to_string()
}

fn tmp(name: &str) -> Scratch {
    Scratch::new(&format!("hybrid-{name}"))
}

fn figures(compare: &Value) -> [(f64, f64); 3] {
    let get = |name: &str| {
        let f = compare
            .as_array()
            .unwrap()
            .iter()
            .find(|f| f["estimator"] == name)
            .unwrap_or_else(|| panic!("no {name} in {compare}"));
        (
            f["raw_rmse_um"].as_f64().unwrap(),
            f["fused_rmse_um"].as_f64().unwrap(),
        )
    };
    [get("gpr"), get("cnn"), get("hybrid")]
}

/// `track --sim` on robot-a with `--estimator hybrid --compare` (tract, a 3 um sine of
/// 10 s period, 10 s at 50 frames/s, the filter trusting each measurement) at the pose
/// and seed given, plus `extra` arguments; the JSON summary.
fn hybrid_run(pitch: &str, roll: &str, seed: &str, extra: &[&str]) -> Value {
    let model = robot_a();
    let mut args = vec![
        "track",
        "--sim",
        "--scene",
        "robot-a",
        "--estimator",
        "hybrid",
        "--compare",
        "--cnn-model",
        &model,
        "--backend",
        "tract",
        "--pitch-deg",
        pitch,
        "--roll-deg",
        roll,
        "--trajectory",
        "sine",
        "--amplitude-um",
        "3",
        "--period-s",
        "10",
        "--duration-s",
        "10",
        "--process-noise",
        "1e9",
        "--seed",
        seed,
        "--json",
    ];
    args.extend_from_slice(extra);
    let o = zfocus(&args);
    assert!(o.status.success(), "{}", stderr(&o));
    one_json_object(&o)["summary"].clone()
}

/// The README's run: robot-a at an off-grid pose (7, -4 degrees: between the calibrated
/// 10-degree poses), a 3 um sine, 10 s at 50 frames/s, the defaults (the CNN's
/// probability-weighted depth, increments' sigma x 2, gate 1.5 sigma). Measured when
/// written: fused RMSE gpr 0.224, cnn 0.210, hybrid 0.161 um; the controller's own hybrid
/// the same.
///
/// Table 2's ordering, hybrid < CNN < GPR, holds on this run and is asserted; over the
/// benchmark's poses it holds on the medians, not in every run (README,
/// scripts/bench-hybrid.sh).
#[test]
fn issue_6_hybrid_beats_cnn_and_gpr_on_robot_a() {
    let s = &hybrid_run("7", "-4", "1", &[]);
    assert_eq!(s["frames"], 500);
    assert_eq!(s["estimator"], "hybrid");
    assert_eq!(s["gpr_pose"], "pitch10_roll0", "{s}");
    let [(gpr_raw, gpr), (cnn_raw, cnn), (_, hybrid)] = figures(&s["compare"]);
    // Table 2's ordering on the fused estimates, the hybrid by a clear margin.
    assert!(
        hybrid < 0.85 * cnn && cnn < gpr,
        "gpr {gpr}, cnn {cnn}, hybrid {hybrid}"
    );
    // The numbers, with margins: the CNN's probability-weighted depth is finer than its 1 um
    // levels (width / sqrt(12) = 0.29); the GPR calibrated 3-4 degrees away from the
    // robot's pose is biased.
    assert!((0.17..0.25).contains(&cnn), "cnn {cnn}");
    assert!((0.16..0.25).contains(&cnn_raw), "cnn raw {cnn_raw}");
    assert!(
        (0.15..0.4).contains(&gpr) && (0.15..0.4).contains(&gpr_raw),
        "gpr {gpr} {gpr_raw}"
    );
    assert!((0.12..0.2).contains(&hybrid), "hybrid {hybrid}");
    // The controller fused the same measurements the replay did.
    let controller = s["fused_rmse_um"].as_f64().unwrap();
    assert!(
        (controller - hybrid).abs() < 0.01,
        "controller {controller}, replay {hybrid}"
    );
    // One absolute and one increment a frame (the first frame has no increment), less the
    // increments the gate dropped (none on this run when written).
    let gated = s["increments_gated"].as_u64().unwrap();
    assert!(gated < 25, "{s}");
    assert_eq!(s["accepted"].as_u64().unwrap(), 999 - gated, "{s}");
    assert_eq!(s["frames_without_gpr"], 0);
    let calibrated = s["calibrated_poses"].as_array().unwrap();
    assert!(calibrated.iter().any(|p| p == "pitch10_roll0"), "{s}");
}

/// The hybrid on robot-a at (-13, 6) degrees, between the grid's poses and far from the
/// gpr estimator's (-10, 10): its selected pose models fold near focus. With the default
/// gate (1.5 sigma) the increments whose model disagrees with the CNN are dropped; without
/// it (`--increment-gate none`) they take away the hybrid's gain over the CNN. Measured
/// when written: cnn 0.203; hybrid 0.202 with the gate (65 increments dropped), 0.251
/// without; since issue 16's filter (manoeuvre compensation and re-acquisition absorb
/// part of a fold): cnn 0.2025, hybrid 0.187 with the gate (59 dropped), 0.202 without.
#[test]
fn the_gate_drops_increments_of_a_folding_pose_model() {
    let run = |gate: &str| hybrid_run("-13", "6", "2", &["--increment-gate", gate]);
    let (on, off) = (run("1.5"), run("none"));
    let gated = on["increments_gated"].as_u64().unwrap();
    assert_eq!(off["increments_gated"], 0);
    assert_eq!(off["accepted"], 999, "{off}");
    assert!((30..150).contains(&gated), "{on}");
    assert_eq!(on["accepted"].as_u64().unwrap(), 999 - gated, "{on}");
    let [_, (_, cnn), (_, hybrid_on)] = figures(&on["compare"]);
    let [_, (_, cnn_off), (_, hybrid_off)] = figures(&off["compare"]);
    // The CNN is the same either way.
    assert!((cnn - cnn_off).abs() < 1e-9, "{cnn} {cnn_off}");
    // Without the gate the folded increments take the hybrid's whole gain over the CNN;
    // with it the hybrid beats both.
    assert!(
        hybrid_off > 0.98 * cnn,
        "hybrid without the gate {hybrid_off}, cnn {cnn}"
    );
    assert!(
        hybrid_on < 0.97 * cnn && hybrid_on < 0.95 * hybrid_off,
        "hybrid with the gate {hybrid_on}, without {hybrid_off}, cnn {cnn}"
    );
}

/// `analyze --estimator` on a recorded video and a pose-keyed set from `calibrate --pose
/// --add-to`: all three estimators run through the filter, with finite figures.
#[test]
fn analyze_runs_the_estimators_on_a_recorded_video() {
    let d = tmp("analyze");
    let (video, set) = (d.join("v.tif"), d.join("set.json"));
    let (video, set) = (video.to_str().unwrap(), set.to_str().unwrap());
    let o = zfocus(&[
        "sim",
        "video",
        "--scene",
        "robot-a",
        "--trajectory",
        "sine",
        "--amplitude-um",
        "2",
        "--period-s",
        "4",
        "--fps",
        "50",
        "--duration-s",
        "2",
        "--out",
        video,
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let m = d.join("m.json");
    let o = zfocus(&[
        "calibrate",
        "--sim",
        "--scene",
        "robot-a",
        "--z-from-um",
        "-3",
        "--z-to-um",
        "3",
        "--step-um",
        "0.05",
        "--features",
        "all",
        "--pose",
        "pitch0_roll0",
        "--add-to",
        set,
        "--out",
        m.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let truth = d.join("v.csv");
    let out = d.join("depth.csv");
    let o = zfocus(&[
        "analyze",
        "--estimator",
        "hybrid",
        "--compare",
        "--model",
        set,
        "--pose",
        "pitch0_roll0",
        "--cnn-model",
        &robot_a(),
        "--backend",
        "tract",
        video,
        "--truth",
        truth.to_str().unwrap(),
        "--z-column",
        "defocus_um",
        "--process-noise",
        "1e9",
        "--out",
        out.to_str().unwrap(),
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v = one_json_object(&o);
    assert_eq!(v["frames"], 100);
    let figs = figures(&v["compare"]);
    for (raw, fused) in figs {
        assert!(
            raw.is_finite() && fused.is_finite() && fused < 0.6,
            "{figs:?}"
        );
    }
    // At the calibrated pose the GPR is accurate (CV RMSE about 0.01 um).
    assert!(figs[0].1 < 0.1, "{figs:?}");
    let csv = std::fs::read_to_string(&out).unwrap();
    assert!(csv.starts_with("frame,time_s,raw_um,fused_um,fused_sigma_um,cnn_pose,truth_um\n"));
    assert_eq!(csv.lines().count(), 101);
}

#[test]
fn bad_estimator_combinations_are_refused() {
    let d = tmp("errors");
    let missing = d.join("nope.onnx");
    let missing = missing.to_str().unwrap();
    let out = d.join("o.csv");
    let out = out.to_str().unwrap();
    let base = ["track", "--sim", "--duration-s", "1", "--json"];
    let cases: Vec<(Vec<&str>, &str)> = vec![
        (
            vec!["--scene", "platform-a", "--estimator", "cnn"],
            "there is no CNN for platform-a",
        ),
        (
            vec!["--scene", "platform-b", "--estimator", "gpr", "--compare"],
            "there is no CNN for platform-b",
        ),
        (
            vec!["--scene", "platform-a", "--gpr-set", "s.json"],
            "--gpr-set is for the robots",
        ),
        (
            vec![
                "--scene",
                "robot-a",
                "--estimator",
                "cnn",
                "--cnn-model",
                missing,
            ],
            "no such file",
        ),
        (
            vec!["--scene", "robot-a", "--model", "m.json"],
            "use --gpr-set",
        ),
        (
            vec!["--scene", "robot-a", "--pitch-deg", "40"],
            "--pitch-deg 40",
        ),
        (vec!["--scene", "pipette"], "--scene pipette"),
        (
            vec!["--scene", "robot-a", "--increment-sigma-scale", "0"],
            "`0`: give a positive factor on the increments' sigma",
        ),
        (
            vec!["--scene", "robot-a", "--increment-gate=-1"],
            "give a positive number of standard deviations, or `none`",
        ),
    ];
    for (extra, want) in cases {
        let mut args: Vec<&str> = base.to_vec();
        args.extend(extra.iter());
        let o = zfocus(&args);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {}", stderr(&o));
        let v = one_json_object(&o);
        let e = v["error"].as_str().unwrap();
        assert!(e.contains(want), "{args:?}: {e}");
    }
    let cases: Vec<(Vec<&str>, &str)> = vec![
        (vec!["--estimator", "cnn"], "needs the CNN: --cnn-model"),
        (
            vec!["--estimator", "hybrid", "--cnn-model", missing],
            "needs the GPR: --model",
        ),
        (vec!["--compare"], "--compare needs --estimator"),
        (
            vec!["--cnn-model", missing],
            "--cnn-model goes with --estimator",
        ),
    ];
    for (extra, want) in cases {
        let mut args = vec!["analyze", "x.tif", "--out", out, "--json"];
        args.extend(extra.iter());
        let o = zfocus(&args);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {}", stderr(&o));
        let e = one_json_object(&o)["error"].as_str().unwrap().to_owned();
        assert!(e.contains(want), "{args:?}: {e}");
    }
    // A missing CNN file found at run time (after validation): exit 1, named.
    let o = zfocus(&[
        "analyze",
        "--estimator",
        "cnn",
        "--cnn-model",
        missing,
        "x.tif",
        "--out",
        out,
        "--json",
    ]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    let e = one_json_object(&o)["error"].as_str().unwrap().to_owned();
    assert!(e.contains("nope.onnx") && e.contains("no such file"), "{e}");
}
