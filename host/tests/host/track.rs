//! `zfocus track` and `zfocus fuse` end to end: the loop frame -> focus measures ->
//! GPR -> Measurement -> the controller's filter (and lock) on the simulated rig,
//! and the same filter offline over a CSV. The runs share the model `track` would
//! calibrate by itself (`support::track_model_file`), made once for the binary.

use crate::support::{one_json_object as json_of, zfocus, Scratch};

#[test]
fn tracking_a_sine_the_fused_estimate_beats_the_raw_gpr() {
    let dir = Scratch::new("track");
    let trace = dir.join("trace.csv");
    let model = crate::support::track_model_file().to_str().unwrap();
    let o = zfocus(&[
        "track",
        "--sim",
        "--model",
        model,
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
    // Issue 16: tracking without the lock runs the IMM on the input-noise sigma, which
    // follows the error (it spans a decade on a sine through the steep bands).
    assert_eq!(
        (&s["filter"], &s["sigma_mode"]),
        (&"imm".into(), &"input-noise".into())
    );
    let text = std::fs::read_to_string(&trace).unwrap();
    let sigmas: Vec<f64> = text
        .lines()
        .skip(1)
        .map(|l| l.split(',').nth(4).unwrap().parse().unwrap())
        .collect();
    let (lo, hi) = sigmas
        .iter()
        .fold((f64::INFINITY, 0.0f64), |(a, b), &v| (a.min(v), b.max(v)));
    assert!(hi > 5.0 * lo, "sigma sent {lo}..{hi} um");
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
    let model = crate::support::track_model_file().to_str().unwrap();
    let run = |corrupt: &str| {
        let o = zfocus(&[
            "track",
            "--sim",
            "--model",
            model,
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
        // The lock's correction needs the constant-velocity filter's rate (issue 16).
        assert_eq!(s["filter"], "cv", "{s}");
    }
    // On the clean link a retry comes only from a reply slower than the 20 ms wall-clock
    // timeout (a machine busy elsewhere stalling the rig thread): a handful at most.
    assert!(clean["retries"].as_u64().unwrap() <= 5, "{clean}");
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

/// Issue 23: `--latency` splits each frame's way from the host to the piezo into its
/// stages, the simulated controller's included, and the figures add up.
#[test]
fn latency_reports_every_stage_from_the_frame_to_the_dac() {
    let model = crate::support::track_model_file().to_str().unwrap();
    let o = zfocus(&[
        "track",
        "--sim",
        "--model",
        model,
        "--trajectory",
        "sine",
        "--amplitude-um",
        "1",
        "--period-s",
        "5",
        "--start-um",
        "1",
        "--duration-s",
        "2",
        "--fps",
        "50",
        "--lock",
        "--latency",
        "--json",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let l = &json_of(&o)["summary"]["latency"];
    assert_eq!(l["frames"], 100, "{l}");
    // The last frame's DAC write comes after the run: every other frame's record is read.
    assert_eq!(l["frames_with_controller"], 99, "{l}");
    let moving = l["frames_moving_the_piezo"].as_u64().unwrap();
    assert!(
        moving >= 50,
        "the lock moved the piezo on {moving} frames of 100: {l}"
    );
    let stage = |name: &str| {
        l["stages"]
            .as_array()
            .unwrap()
            .iter()
            .find(|s| s["stage"] == name)
            .unwrap_or_else(|| panic!("no stage {name}: {l}"))
            .clone()
    };
    let median = |name: &str| stage(name)["median_us"].as_f64().unwrap();
    for name in [
        "measure",
        "estimate",
        "encode",
        "link",
        "decode (controller)",
        "filter",
        "lock",
        "decode (host)",
        "DAC write",
    ] {
        let s = stage(name);
        let (m, p99, max) = (
            s["median_us"].as_f64().unwrap(),
            s["p99_us"].as_f64().unwrap(),
            s["max_us"].as_f64().unwrap(),
        );
        assert!(m > 0.0 && m <= p99 && p99 <= max, "{name}: {s}");
    }
    assert!(
        l["stages"]
            .as_array()
            .unwrap()
            .iter()
            .all(|s| s["stage"] != "cnn"),
        "the GPR path runs no CNN: {l}"
    );
    // The piezo writes the lock's correction while the measurement is handled (issue
    // 23), not at its next 100 us update: no frame waits for a tick, and the write is
    // done by the time the answer is in.
    assert!(
        l["stages"]
            .as_array()
            .unwrap()
            .iter()
            .all(|s| s["stage"] != "update tick"),
        "{l}"
    );
    assert_eq!(stage("DAC write")["clock"], "controller");
    // The host's measure and estimate are inside the time to the controller's answer, and
    // the applied figure is bounded by it.
    let to_ack = l["to_ack"]["median_us"].as_f64().unwrap();
    assert!(median("measure") + median("estimate") < to_ack, "{l}");
    let applied = l["applied"]["median_us"].as_f64().unwrap();
    assert!(
        applied > median("measure") + median("estimate")
            && applied <= l["to_ack"]["max_us"].as_f64().unwrap(),
        "{l}"
    );
}

/// Issue 23: `--busy-poll-us` changes how the link waits, never what it carries: the same
/// seed gives the same trace and the same figures, the link is still timed, and no
/// request was sent twice.
#[test]
fn busy_polling_the_link_changes_its_timing_not_the_run() {
    let dir = Scratch::new("track-busy-poll");
    let run = |busy: &str, name: &str| {
        let trace = dir.join(name);
        let o = sim_track(&[
            "--trajectory",
            "sine",
            "--amplitude-um",
            "1",
            "--period-s",
            "5",
            "--duration-s",
            "2",
            "--lock",
            "--latency",
            "--busy-poll-us",
            busy,
            "--out",
            trace.to_str().unwrap(),
        ]);
        let mut summary = json_of(&o)["summary"].clone();
        let latency = summary.as_object_mut().unwrap().remove("latency").unwrap();
        (std::fs::read(&trace).unwrap(), summary, latency)
    };
    let (sleeping, s0, _) = run("0", "sleeping.csv");
    let (spinning, s1, l1) = run("2000", "spinning.csv");
    assert_eq!(sleeping.len(), spinning.len());
    assert!(sleeping == spinning, "the traces differ");
    assert_eq!(s0, s1);
    assert_eq!(s1["frames"], 100);
    assert_eq!(s1["retries"], 0, "{s1}");
    assert_eq!(l1["frames"], 100, "{l1}");
    let link = l1["stages"]
        .as_array()
        .unwrap()
        .iter()
        .find(|s| s["stage"] == "link")
        .unwrap()["median_us"]
        .as_f64()
        .unwrap();
    assert!(link > 0.0 && link < 2000.0, "link {link} us");
}

#[test]
fn issue16_a_step_s_rejected_frame_settles_at_its_measurement_a_frame_late() {
    // 0.5 um steps every second: each step's first frame is beyond the gate (a lone jump
    // is an outlier or a step, and one frame cannot tell), the filter re-acquires on the
    // next, and that confirms the rejected frame as motion.
    let dir = Scratch::new("track-steps");
    let trace = dir.join("steps.csv");
    let o = sim_track(&[
        "--steps-um",
        "0.5",
        "--period-s",
        "2",
        "--duration-s",
        "3.5",
        "--out",
        trace.to_str().unwrap(),
    ]);
    let s = &json_of(&o)["summary"];
    let f = |k: &str| s[k].as_f64().unwrap();
    assert_eq!(
        (&s["reversed"], &s["reacquisitions"]),
        (&3.into(), &3.into()),
        "{s}"
    );
    assert_eq!(s["longest_rejection_run"], 1, "{s}");
    // On the frame, the controller's estimate is its prediction, 0.5 um off, three times;
    // settled, the run beats the raw GPR.
    assert!(f("fused_over_raw") > 3.0, "{s}");
    assert!(f("settled_over_raw") <= 1.0, "{s}");
    let text = std::fs::read_to_string(&trace).unwrap();
    let mut header = text.lines().next().unwrap().split(',');
    assert_eq!(header.nth(11), Some("settled_um"));
    let mut settled_outliers = 0;
    for line in text.lines().skip(1) {
        let c: Vec<&str> = line.split(',').collect();
        let num = |i: usize| c[i].parse::<f64>().unwrap();
        if c[8] == "outlier" {
            // truth, raw, fused, settled
            assert!((num(5) - num(2)).abs() > 0.4, "{line}");
            assert_eq!(num(11), num(3), "{line}");
            assert!((num(11) - num(2)).abs() < 0.05, "{line}");
            settled_outliers += 1;
        } else if c[8] == "fused" {
            assert_eq!(c[11], c[5], "{line}");
        }
    }
    assert_eq!(settled_outliers, 3);
    // From -1.5 um the square wave stays within -1.5..-1.0 um: run, not refused (the
    // default --amplitude-um 2 is not the steps' reach).
    sim_track(&[
        "--steps-um",
        "0.5",
        "--start-um",
        "-1.5",
        "--duration-s",
        "0.2",
    ]);
}

/// `zfocus track --sim` on the shared platform model with `args` and `--json`, which must
/// succeed.
fn sim_track(args: &[&str]) -> std::process::Output {
    let model = crate::support::track_model_file().to_str().unwrap();
    let mut all = vec!["track", "--sim", "--model", model];
    all.extend_from_slice(args);
    all.push("--json");
    let o = zfocus(&all);
    assert!(
        o.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&o.stdout)
    );
    o
}

#[test]
fn issue16_the_lock_engaged_beyond_the_calibration_never_claims_focus() {
    // 13 um off, far outside the model's +-3 um: the GPR says about 0 um. Its depth goes out
    // with the GP's own sigma (microns), not the input-noise sigma (whose gradient term
    // vanishes there: a few nm), and the lock does not call an estimate that uncertain
    // Locked. It is lost with its reason, within its 10 um travel budget.
    let dir = Scratch::new("track-lock-blind");
    for (start, sigma) in [
        ("13", "input-noise"),
        ("-13", "input-noise"),
        ("13", "auto"),
    ] {
        let trace = dir.join(format!("t{start}{sigma}.csv"));
        let o = sim_track(&[
            "--lock",
            "--trajectory",
            "static",
            "--start-um",
            start,
            "--sigma-scale",
            sigma,
            "--duration-s",
            "6",
            "--out",
            trace.to_str().unwrap(),
        ]);
        let s = &json_of(&o)["summary"];
        assert_eq!(
            s["frames_to_lock"],
            serde_json::Value::Null,
            "{start} {sigma}: {s}"
        );
        assert_eq!(s["lock_losses"], 1, "{start} {sigma}: {s}");
        let reason = s["lost_reasons"][0].as_str().unwrap();
        assert!(["travel", "diverging"].contains(&reason), "{s}");
        // It says it could not see: most frames were beyond the calibration.
        assert!(s["frames_out_of_range"].as_u64().unwrap() > 150, "{s}");
        let text = std::fs::read_to_string(&trace).unwrap();
        let rows: Vec<Vec<f64>> = text
            .lines()
            .skip(1)
            .map(|l| {
                l.split(',')
                    .map(|v| v.parse().unwrap_or(f64::NAN))
                    .collect()
            })
            .collect();
        // The first frame's sigma sent: the GP's, beyond a micron.
        assert!(
            rows[0][4] > 1.0,
            "{start} {sigma}: sigma sent {}",
            rows[0][4]
        );
        for (i, l) in text.lines().skip(1).enumerate() {
            assert!(!l.contains(",locked,"), "{start} {sigma}: frame {i} {l}");
        }
        assert!(
            text.lines().nth(1).unwrap().contains(",out_of_range,"),
            "{text:.300}"
        );
        // Moved at most the travel budget (10 um) plus one correction from the start.
        let start: f64 = start.parse().unwrap();
        let moved = rows
            .iter()
            .map(|r| (r[2] - start).abs())
            .fold(0.0, f64::max);
        assert!(moved <= 10.2, "{start} {sigma}: moved {moved} um");
    }
}

#[test]
fn the_family_writes_each_trajectory_s_trace_and_keeps_files_that_exist() {
    let dir = Scratch::new("track-family-out");
    let model = crate::support::track_model_file().to_str().unwrap();
    let run = |out: &std::path::Path, extra: &[&str]| {
        let mut args = vec![
            "track",
            "--sim",
            "--family",
            "--model",
            model,
            "--duration-s",
            "0.4",
            "--out",
            out.to_str().unwrap(),
            "--json",
        ];
        args.extend_from_slice(extra);
        zfocus(&args)
    };
    // A trace that exists is refused before anything runs, and left as it was.
    let kept = dir.join("kept");
    std::fs::create_dir_all(&kept).unwrap();
    std::fs::write(kept.join("triangle-2.5um-3s.csv"), "mine\n").unwrap();
    let o = run(&kept, &[]);
    assert!(!o.status.success());
    let err = json_of(&o)["error"].as_str().unwrap().to_owned();
    assert!(
        err.contains("triangle-2.5um-3s.csv") && err.contains("exists"),
        "{err}"
    );
    assert_eq!(
        std::fs::read_to_string(kept.join("triangle-2.5um-3s.csv")).unwrap(),
        "mine\n"
    );
    assert_eq!(std::fs::read_dir(&kept).unwrap().count(), 1);
    // --report plots one run: refused with the family, not ignored.
    let o = run(
        &dir.join("r"),
        &["--report", dir.join("plots").to_str().unwrap()],
    );
    assert!(!o.status.success());
    assert!(json_of(&o)["error"]
        .as_str()
        .unwrap()
        .contains("--report plots one run"));
    // A new folder: one trace per row, 20 frames each.
    let out = dir.join("traces");
    let o = run(&out, &[]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let j = json_of(&o);
    let rows = j["rows"].as_array().unwrap();
    let written = j["written"].as_array().unwrap();
    assert_eq!((rows.len(), written.len()), (13, 13));
    for name in [
        "sine-2um-5s.csv",
        "triangle-1um-2s.csv",
        "random-walk-0.05um.csv",
        "steps-up-0.5um-2s.csv",
        "steps-down-0.5um-2s.csv",
    ] {
        let text = std::fs::read_to_string(out.join(name)).unwrap();
        assert!(text.starts_with("frame,time_s,truth_um,raw_um"), "{name}");
        assert_eq!(text.lines().count(), 21, "{name}");
    }
    // The traces are the rows' runs: the sine's truth climbs from 0 toward 2 um.
    let sine = std::fs::read_to_string(out.join("sine-2um-5s.csv")).unwrap();
    let last: Vec<&str> = sine.lines().last().unwrap().split(',').collect();
    let truth: f64 = last[2].parse().unwrap();
    assert!(truth > 0.5 && truth < 1.0, "{truth}");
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
        "frame,time_s,raw_um,fused_um,fused_sigma_um,rate_um_per_s,status,truth_um,settled_um\n"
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
fn fuse_with_the_imm_follows_a_walk_and_a_sine_better_than_constant_velocity() {
    // Issue 16: noise as the rig's GPR makes it (3 nm in four frames of five, 30 nm in the
    // fifth, each frame's own sigma sent; seeded), on a random walk of 50 nm RMS per 20 ms
    // frame (no rate to extrapolate) and on a 2 um / 3 s sine (turning points).
    let dir = Scratch::new("fuse-imm");
    let input = dir.join("m.csv");
    let mut rng = zfocus::rng::SplitMix64::new(16);
    let mut uniform = move || rng.next_f64();
    let gauss = move |u: &mut dyn FnMut() -> f64| {
        let (u1, u2) = (u().max(1e-300), u());
        (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
    };
    let mut write = |path: &std::path::Path, truth: &dyn Fn(f64, f64) -> f64| {
        let mut text = String::from("frame,time_s,depth_um,sigma_um,truth_um\n");
        let mut walked = 0.0;
        for i in 0..1500 {
            let t = f64::from(i) * 0.02;
            walked += 0.05 * gauss(&mut uniform);
            let s = if uniform() < 0.2 { 0.03 } else { 0.003 };
            let x = truth(t, walked);
            text.push_str(&format!(
                "{i},{t},{},{s},{x}\n",
                x + s * gauss(&mut uniform)
            ));
        }
        std::fs::write(path, text).unwrap();
    };
    write(&input, &|_, walked| walked);
    let sine = dir.join("sine.csv");
    write(&sine, &|t, _| {
        2.0 * (2.0 * std::f64::consts::PI * t / 3.0).sin()
    });
    let ratio = |input: &std::path::Path, extra: &[&str]| {
        let out = dir.join("f.csv");
        let mut args = vec!["fuse", "--input", input.to_str().unwrap()];
        args.extend_from_slice(extra);
        args.extend_from_slice(&["--out", out.to_str().unwrap(), "--force", "--json"]);
        let o = zfocus(&args);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stdout));
        let v = json_of(&o);
        let s = &v["summary"];
        (
            s["fused_rmse_um"].as_f64().unwrap() / s["raw_rmse_um"].as_f64().unwrap(),
            v["tuning"]["imm"].clone(),
        )
    };
    // The default is the IMM (fuse runs no lock).
    let (cv, none) = ratio(&input, &["--filter", "cv"]);
    let (imm, tuning) = ratio(&input, &[]);
    let (sine_cv, _) = ratio(&sine, &["--filter", "cv"]);
    let (sine_imm, _) = ratio(&sine, &[]);
    println!("fused / raw: walk cv {cv:.3}, imm {imm:.3}; sine cv {sine_cv:.3}, imm {sine_imm:.3}");
    assert!(none.is_null(), "{none}");
    assert_eq!(tuning["walk_noise_nm2_per_s"], 3e5, "{tuning}");
    // Measured: walk cv 1.096, imm 1.005; sine cv 0.466, imm 0.306.
    assert!(imm < 1.02 && imm < 0.95 * cv, "walk: imm {imm}, cv {cv}");
    assert!(
        sine_imm < 0.4 && sine_imm < 0.8 * sine_cv,
        "sine: imm {sine_imm}, cv {sine_cv}"
    );
    // The IMM's own flags need it, and each is checked as the firmware checks it.
    for (extra, want) in [
        (
            vec!["--filter", "cv", "--walk-noise", "1e4"],
            "tune the IMM (--filter imm)",
        ),
        (
            vec!["--filter", "imm", "--process-noise", "1e6"],
            "--process-noise tunes the cv filter",
        ),
        (
            vec!["--filter", "imm", "--stay-probability", "1"],
            "imm.stay_probability",
        ),
        (
            vec!["--filter", "imm", "--jerk-noise", "0"],
            "imm.jerk_noise_nm2_per_s5",
        ),
    ] {
        let unused = dir.join("unused.csv");
        let mut args = vec![
            "fuse",
            "--input",
            input.to_str().unwrap(),
            "--out",
            unused.to_str().unwrap(),
            "--json",
        ];
        args.extend_from_slice(&extra);
        let o = zfocus(&args);
        assert_eq!(o.status.code(), Some(2), "{extra:?}");
        let e = json_of(&o)["error"].as_str().unwrap().to_owned();
        assert!(e.contains(want), "{extra:?}: {e}");
        assert!(!unused.exists());
    }
}

#[test]
fn track_refuses_what_it_cannot_do() {
    for (args, want) in [
        (vec!["track", "--json"], "track needs a rig: --sim"),
        (
            vec!["track", "--port", "/dev/null", "--json"],
            "track --port needs --camera gige[:ID]",
        ),
        (
            vec!["track", "--sim", "--pixel-format", "Mono16", "--json"],
            "are for a live camera on --port",
        ),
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
        // Steps reach the farther of --start-um and --start-um + UM, not the amplitude.
        (
            vec![
                "track",
                "--sim",
                "--steps-um",
                "2",
                "--start-um",
                "1.5",
                "--json",
            ],
            "reach 3.50 um",
        ),
        (
            vec!["track", "--sim", "--steps-um", "nan", "--json"],
            "--steps-um NaN must be a non-zero height",
        ),
        (
            vec!["track", "--sim", "--steps-um", "0", "--json"],
            "--steps-um 0 must be a non-zero height",
        ),
        (
            vec!["track", "--sim", "--family", "--latency", "--json"],
            "--latency reports one run",
        ),
        (
            vec!["track", "--sim", "--busy-poll-us", "10001", "--json"],
            "--busy-poll-us 10001 is too long: at most 10000",
        ),
        (
            vec![
                "track",
                "--piezo",
                "pi-gcs:/dev/null",
                "--busy-poll-us",
                "100",
                "--json",
            ],
            "the vendor controllers' links do not busy-poll",
        ),
        // Issue 20: the offload flags.
        (
            vec![
                "track",
                "--sim",
                "--lock",
                "--offload-speed-um-per-s",
                "10",
                "--json",
            ],
            "needs --offload-band-um",
        ),
        (
            vec![
                "track",
                "--sim",
                "--lock",
                "--offload-band-um",
                "50",
                "--json",
            ],
            "0..50 um",
        ),
        (
            vec![
                "track",
                "--sim",
                "--lock",
                "--trajectory",
                "ramp",
                "--rate-um-per-s",
                "0",
                "--json",
            ],
            "--rate-um-per-s 0",
        ),
        (
            vec![
                "track",
                "--sim",
                "--lock",
                "--trajectory",
                "ramp",
                "--amplitude-um",
                "20000",
                "--duration-s",
                "10",
                "--json",
            ],
            "12000 um",
        ),
        (
            vec![
                "sim",
                "video",
                "--scene",
                "platform-a",
                "--trajectory",
                "ramp",
                "--out",
                "/nonexistent-zfocus-dir/x.tif",
                "--json",
            ],
            "for `zfocus track --lock`",
        ),
    ] {
        let o = zfocus(&args);
        assert_eq!(o.status.code(), Some(2), "{args:?}");
        let e = json_of(&o)["error"].as_str().unwrap().to_owned();
        assert!(e.contains(want), "{args:?}: {e}");
    }
}

/// The library's loop (`zfocus::track::track`), as the service and other programs call
/// it: the simulated camera on a stepped rig, the shared platform-a model, the lock on.
mod library {
    use std::time::Duration;

    use zfocus::hybrid::{Estimator, HybridEstimator};
    use zfocus::sim::camera::{
        renderer_for, FixedStage, Mount, RigStage, SimCamera, SimCameraConfig,
    };
    use zfocus::sim::{Scene, SimSession, Trajectory};
    use zfocus::track::{track, TrackError, TrackOptions};
    use zfocus::{Axis, Stage as _};

    fn estimator() -> HybridEstimator {
        crate::support::platform_gpr_estimator()
    }

    fn config(object: Trajectory, frames: usize) -> SimCameraConfig {
        SimCameraConfig {
            object,
            focal_plane_z_um: 50.0,
            mount: Mount::Piezo,
            pose: None,
            fps: 50.0,
            frames: Some(frames),
            seed: 5,
        }
    }

    #[test]
    fn the_lock_brings_an_object_1_um_off_into_focus_and_is_released_at_the_end() {
        let sim = SimSession::stepped().unwrap();
        let mut stage = sim.stage().unwrap();
        stage.move_to(Axis::Piezo, 50.0).unwrap();
        stage.pause(Duration::from_millis(200)).unwrap();
        let scene = Scene::by_name("platform-a").unwrap();
        let mut camera = SimCamera::new(
            renderer_for(scene).unwrap(),
            RigStage::new(sim.rig()),
            config(Trajectory::Static { z_um: 1.0 }, 100),
        );
        let run = track(
            &mut stage,
            &mut camera,
            &mut estimator(),
            &TrackOptions {
                estimator: Estimator::Gpr,
                frames: 100,
                lock_target_um: Some(0.0),
                latency: Duration::from_millis(2),
                keep_estimates: true,
            },
        )
        .unwrap();
        assert_eq!(run.rows.len(), 100);
        assert_eq!(run.run.len(), 100);
        assert_eq!(run.lock_losses, 0);
        let to_lock = run.frames_to_lock.expect("the lock locked");
        assert!(to_lock <= 20, "{to_lock} frames to lock");
        let last = run.rows.last().unwrap();
        assert!(
            last.truth_um.abs() < 0.05,
            "final defocus {} um",
            last.truth_um
        );
        // The piezo took the object's 1 um: it sits about 1 um below the focal plane.
        assert!(
            (last.piezo_um - 49.0).abs() < 0.05,
            "piezo at {} um",
            last.piezo_um
        );
        assert!(
            run.lock_residual_um(0.0) < 0.05,
            "{}",
            run.lock_residual_um(0.0)
        );
        assert!(run.raw_rmse_um() < 0.05 && run.fused_rmse_um().unwrap() < 0.05);
        // Released at the end.
        let state = stage.focus_state().unwrap();
        assert_eq!(state.lock, zfocus_protocol::LockPhase::Idle);
    }

    /// A platform on the piezo, which rides on the manipulator's z: `amplitude_um` up at
    /// 5 um/s, `hold_s` at the top, and back, tracked with the lock at 50 frames/s.
    fn climb(
        sim: &SimSession,
        amplitude_um: f64,
        hold_s: f64,
        frames: usize,
    ) -> zfocus::track::TrackRun {
        let mut stage = sim.stage().unwrap();
        stage.move_to(Axis::Piezo, 50.0).unwrap();
        stage.pause(Duration::from_millis(200)).unwrap();
        let scene = Scene::by_name("platform-a").unwrap();
        let manipulator_ref_um = sim.rig().truth().manipulator_nm / 1000.0;
        let mut camera = SimCamera::new(
            renderer_for(scene).unwrap(),
            RigStage::new(sim.rig()),
            SimCameraConfig {
                mount: Mount::Stacked { manipulator_ref_um },
                ..config(
                    Trajectory::Ramp {
                        start_um: 0.0,
                        amplitude_um,
                        rate_um_per_s: 5.0,
                        hold_s,
                    },
                    frames,
                )
            },
        );
        track(
            &mut stage,
            &mut camera,
            &mut estimator(),
            &TrackOptions {
                estimator: Estimator::Gpr,
                frames,
                lock_target_um: Some(0.0),
                latency: Duration::from_millis(2),
                keep_estimates: false,
            },
        )
        .unwrap()
    }

    #[test]
    fn issue20_the_lock_hands_a_60_um_climb_over_to_the_manipulator_and_back() {
        let sim = SimSession::stepped().unwrap();
        let run = climb(&sim, 60.0, 0.0, 1_250);
        let handovers = run.handovers(0.0, 1.0);
        let residual = run.lock_residual_um(0.0);
        println!(
            "60 um up and back at 5 um/s: residual RMS {residual:.4} um, {} handovers {:?}, \
             manipulator travel {:.1} um, {} frames out of Locked",
            handovers.len(),
            handovers,
            run.manipulator_travel_um(),
            run.frames_out_of_lock
        );
        // The piezo's 40 um from mid-travel to the band: one handover up, one or two down.
        assert!((2..=4).contains(&handovers.len()), "{handovers:?}");
        assert_eq!((run.lock_losses, run.saturations), (0, 0));
        assert!(residual < 0.1, "residual {residual} um");
        for h in &handovers {
            assert!(h.residual_peak_um < 0.3, "{h:?}");
        }
        // The manipulator carried the climb both ways, and the piezo stayed in its travel.
        let travel = run.manipulator_travel_um();
        assert!((60.0..=130.0).contains(&travel), "travel {travel} um");
        let piezo_alone = |r: &zfocus::track::TrackRow| {
            r.piezo_um - (r.manipulator_um - run.rows[0].manipulator_um)
        };
        assert!(run
            .rows
            .iter()
            .all(|r| (0.0..=100.0).contains(&piezo_alone(r))));
        let worst = run
            .rows
            .iter()
            .skip(run.frames_to_lock.unwrap_or(0))
            .fold(0.0f64, |m, r| m.max(r.truth_um.abs()));
        assert!(worst < 0.3, "worst defocus after lock {worst} um");
    }

    #[test]
    fn issue20_an_unhomed_manipulator_leaves_the_lock_saturated_until_the_object_comes_back() {
        let sim = SimSession::spawn(zfocus::sim::SimConfig {
            boot: zfocus::sim::BootState::Fresh,
            ..zfocus::sim::SimConfig::stepped()
        })
        .unwrap();
        // Up 52 um at 5 um/s, 1 s at the top, and back: 2 um beyond the piezo's 50 um of
        // headroom (within the model's +-3 um, so the camera still sees) for 1.8 s.
        let run = climb(&sim, 52.0, 1.0, 1_150);
        println!(
            "52 um climb, manipulator not homed: {} saturations, {} frames saturated, \
             {} handovers, final {:?}, losses {:?}",
            run.saturations,
            run.saturated_frames,
            run.handovers(0.0, 1.0).len(),
            run.final_state.lock,
            run.lost_reasons
        );
        assert_eq!(run.saturations, 1);
        assert!(run.saturated_frames > 50, "{}", run.saturated_frames);
        assert_eq!(run.lock_losses, 0, "{:?}", run.lost_reasons);
        assert_eq!(run.final_state.handovers, 0);
        assert_eq!(run.manipulator_travel_um(), 0.0);
        // Saturated while out of reach, with the piezo at its lower limit; locked again
        // once the object came back.
        let saturated: Vec<&zfocus::track::TrackRow> =
            run.rows.iter().filter(|r| r.lock == "saturated").collect();
        assert!(
            saturated.iter().all(|r| r.piezo_um < 0.5),
            "piezo above its limit while saturated"
        );
        assert_eq!(run.final_state.lock, zfocus_protocol::LockPhase::Locked);
        assert!(run.rows.last().unwrap().truth_um.abs() < 0.1);
    }

    #[test]
    fn frames_without_controller_time_are_refused_and_the_lock_is_released() {
        let sim = SimSession::stepped().unwrap();
        let mut stage = sim.stage().unwrap();
        let scene = Scene::by_name("platform-a").unwrap();
        // A camera whose stage is not the controller's: its frames have no controller time.
        let mut camera = SimCamera::new(
            renderer_for(scene).unwrap(),
            FixedStage {
                piezo_um: 50.0,
                manipulator_um: 12_500.0,
            },
            config(Trajectory::Static { z_um: 0.0 }, 10),
        );
        let err = track(
            &mut stage,
            &mut camera,
            &mut estimator(),
            &TrackOptions {
                estimator: Estimator::Gpr,
                frames: 10,
                lock_target_um: Some(0.0),
                latency: Duration::ZERO,
                keep_estimates: false,
            },
        )
        .unwrap_err();
        assert!(matches!(err.cause(), TrackError::NoControllerTime), "{err}");
        assert!(
            err.to_string().contains("focus lock released"),
            "the error says the lock was released: {err}"
        );
        assert!(!stage.motion_started(), "the lock was left engaged");
        assert_eq!(
            stage.focus_state().unwrap().lock,
            zfocus_protocol::LockPhase::Idle
        );
    }
}

/// Issue 20 on the simulated rig, end to end: a robot climbs 60 um at 5 um/s and stops;
/// the lock hands the climb over to the manipulator the piezo rides on and holds it in
/// focus. With offload off (`--offload-band-um 0`) the same climb saturates the lock,
/// which says so and never moves the manipulator.
#[test]
fn issue20_a_robot_climbing_then_stopping_is_followed_through_the_manipulator() {
    let run = |offload: &[&str]| {
        let mut args = vec![
            "track",
            "--sim",
            "--scene",
            "robot-a",
            "--estimator",
            "gpr",
            "--trajectory",
            "ramp",
            "--amplitude-um",
            "60",
            "--rate-um-per-s",
            "5",
            "--hold-s",
            "inf",
            "--duration-s",
            "16",
            "--fps",
            "50",
            "--lock",
            "--json",
        ];
        args.extend_from_slice(offload);
        let o = zfocus(&args);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stdout));
        json_of(&o)["summary"].clone()
    };
    let on = run(&[]);
    let num = |s: &serde_json::Value, k: &str| s[k].as_f64().unwrap_or(f64::NAN);
    println!("offload on: {on}");
    assert_eq!(on["lock_losses"], 0);
    assert_eq!(on["frames_out_of_lock"], 0);
    assert_eq!(on["saturations"], 0);
    assert!(
        on["handovers"]["count"].as_u64().unwrap() >= 1,
        "{}",
        on["handovers"]
    );
    assert!(
        num(&on["handovers"], "worst_residual_peak_um") < 0.2,
        "{}",
        on["handovers"]
    );
    assert!(
        num(&on, "lock_rms_residual_um") < 0.06,
        "{}",
        on["lock_rms_residual_um"]
    );
    // 60 um up, of which the piezo keeps what lies within its band.
    let travel = num(&on, "manipulator_travel_um");
    assert!((20.0..=80.0).contains(&travel), "travel {travel} um");
    let off = run(&["--offload-band-um", "0"]);
    println!("offload off: {off}");
    assert_eq!(off["manipulator_travel_um"].as_f64(), Some(0.0));
    assert_eq!(off["handovers"]["count"], 0);
    assert!(off["saturations"].as_u64().unwrap() >= 1, "{off}");
    assert!(num(&off, "saturated_s") > 1.0, "{off}");
}
