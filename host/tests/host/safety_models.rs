//! Issue 17, items 3 and 7, as a user meets them: a model that does not fit the camera
//! or the frames is refused, with `analyze`'s message, before anything moves or prints
//! a result; the shipped models work from any directory, and a missing `--model` is
//! named as the model (not as its card).

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use zfocus::cnn::{BackendChoice, Classifier};
use zfocus::depth::{DepthModel, FeatureChoice, FitOptions};
use zfocus::servo::{bench, ServoError, ServoOptions};
use zfocus::sim::rig::{RigCamera, RigCameraConfig};
use zfocus_hil_sim::SimConfig;

use crate::support::{one_json_object, stderr, stdout, zfocus, Scratch};

/// `analyze`'s words for a frame-size mismatch, which every command now gives.
const SIZE_MISMATCH: &str = "the model was calibrated on 256x256 px frames but these are 800x800 px; crop to the calibrated size or recalibrate";

fn repo(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join(rel)
}

fn arg(p: &Path) -> &str {
    p.to_str().expect("UTF-8 test path")
}

/// A fresh, empty folder of this test's own.
fn fresh_dir(name: &str) -> Scratch {
    Scratch::new(&format!("safety-{name}"))
}

/// Runs the binary in `dir` (no models/ there).
fn zfocus_in(dir: &Path, args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_zfocus"))
        .current_dir(dir)
        .args(args)
        .output()
        .expect("run zfocus")
}

fn error_of(o: &Output) -> String {
    one_json_object(o)["error"]
        .as_str()
        .unwrap_or_else(|| panic!("no error in {}", stdout(o)))
        .to_owned()
}

/// Issue 17: `servo --model models/robot-a.onnx` (a pose model of 256x256 robot frames)
/// moved the manipulator 60 um the wrong way. Now refused as a usage error, before the
/// rig starts, with analyze's message and the model named.
#[test]
fn servo_refuses_a_pose_model_before_the_rig_starts() {
    let robot = repo("models/robot-a.onnx");
    let o = zfocus(&[
        "servo",
        "--sim",
        "--start-um",
        "60",
        "--model",
        arg(&robot),
        "--json",
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", stdout(&o));
    let e = error_of(&o);
    assert_eq!(e, format!("--model {}: {SIZE_MISMATCH}", robot.display()));
}

/// The library's side of the same case: `bench` with the pose model on the rig's pipette
/// camera returns the mismatch and the manipulator has not moved by a nanometre.
#[test]
fn the_servo_library_refuses_a_pose_model_and_the_manipulator_stays() {
    let sim = zfocus::sim::SimSession::spawn(SimConfig {
        seed: 5,
        ..SimConfig::stepped()
    })
    .expect("rig");
    let rig = sim.rig();
    let mut stage = sim.stage().expect("stage");
    let mut camera = RigCamera::pipette_rendered_by(
        rig,
        crate::support::pipette_renderer(),
        RigCameraConfig {
            focus_um: 12_500.0,
            fps: 10.0,
            seed: 5,
        },
    )
    .expect("camera");
    let mut robot =
        Classifier::load(&repo("models/robot-a.onnx"), BackendChoice::Tract).expect("loads");
    let before = rig.truth().manipulator_nm;
    let r = bench(
        &mut stage,
        &mut camera,
        &mut robot,
        12_500.0,
        &[60.0],
        &ServoOptions::with_floor(12_350.0),
        |_, _| {},
    );
    let e = r.expect_err("a pose model is refused");
    assert!(matches!(e, ServoError::Misfit(_)), "{e:?}");
    assert_eq!(e.to_string(), SIZE_MISMATCH);
    assert_eq!(rig.truth().manipulator_nm, before, "the manipulator moved");
}

/// Issue 17: `classify --model models/robot-a.onnx` on a pipette frame printed confident
/// poses. Now it prints no row, only the mismatch naming the frame.
#[test]
fn classify_refuses_a_robot_model_on_a_pipette_frame() {
    let robot = repo("models/robot-a.onnx");
    let frame = repo("models/testdata/pipette-c01_0000.png");
    let o = zfocus(&["classify", "--model", arg(&robot), arg(&frame), "--json"]);
    assert_eq!(o.status.code(), Some(1), "{}", stdout(&o));
    let v = one_json_object(&o);
    assert!(v.get("frames").is_none(), "printed results: {v}");
    let e = error_of(&o);
    assert_eq!(
        e,
        format!(
            "--model {} on {}, frame 0: {SIZE_MISMATCH}",
            robot.display(),
            frame.display()
        )
    );
    // The neighbour: the robot's own frame is classified.
    let own = repo("models/testdata/robot-a-c05_0000.png");
    let o = zfocus(&["classify", "--model", arg(&robot), arg(&own), "--json"]);
    assert!(o.status.success(), "{}", stdout(&o));
    assert_eq!(
        one_json_object(&o)["frames"].as_array().map(Vec::len),
        Some(1)
    );
}

/// A GPR model file recorded as calibrated on `w x h` frames of `scene` (a small fit on
/// made-up features: the refusal comes before any estimate).
fn gpr_file(dir: &Path, w: u32, h: u32, scene: &str) -> PathBuf {
    let names = zfocus::calibrate::measure_names();
    let rows: Vec<Vec<f64>> = (0..24)
        .map(|i| {
            let z = -3.0 + 0.25 * f64::from(i);
            names
                .iter()
                .enumerate()
                .map(|(k, _)| (z * (k as f64 + 1.0) * 0.3).sin() + 0.01 * k as f64)
                .collect()
        })
        .collect();
    let z: Vec<f64> = (0..24).map(|i| -3.0 + 0.25 * f64::from(i)).collect();
    let model = DepthModel::fit(
        &names,
        &rows,
        &z,
        &FeatureChoice::Named(vec!["laplacian_variance".into(), "tenengrad".into()]),
        &FitOptions::default(),
    )
    .expect("fit")
    .with_scene(scene)
    .with_frame_size(w, h);
    let path = dir.join(format!("{scene}-{w}x{h}.json"));
    std::fs::write(&path, model.to_json().expect("json")).expect("write");
    path
}

/// Issue 17: a 128x128 GPR model was accepted by `autofocus` on the 256x256 rig and
/// "succeeded" 2 um off. It is refused now, named as `--model` (the check before the
/// placement move, not the first frame's, which does not name it). A model of the
/// right size but another scene is refused too.
#[test]
fn autofocus_refuses_a_model_of_another_size_or_scene_before_placing() {
    let dir = fresh_dir("af");
    let small = gpr_file(&dir, 128, 128, "platform-a");
    let o = zfocus(&[
        "autofocus",
        "--sim",
        "--scene",
        "platform-a",
        "--start-um",
        "2",
        "--strategy",
        "single-shot",
        "--model",
        arg(&small),
        "--json",
    ]);
    assert_eq!(o.status.code(), Some(1), "{}", stdout(&o));
    assert_eq!(
        error_of(&o),
        format!(
            "--model {}: the model was calibrated on 128x128 px frames but these are 256x256 px; crop to the calibrated size or recalibrate",
            small.display()
        )
    );
    let other = gpr_file(&dir, 256, 256, "platform-b");
    let o = zfocus(&[
        "autofocus",
        "--sim",
        "--scene",
        "platform-a",
        "--start-um",
        "2",
        "--strategy",
        "single-shot",
        "--model",
        arg(&other),
        "--json",
    ]);
    assert_eq!(o.status.code(), Some(1), "{}", stdout(&o));
    let e = error_of(&o);
    assert!(
        e.ends_with("was calibrated on the platform-b scene but these frames are of platform-a; use a model of platform-a or recalibrate"),
        "{e}"
    );
}

/// `track --scene robot-a --cnn-model models/robot-b.onnx`: same frame size, another
/// robot. Refused before the rig starts, naming both scenes.
#[test]
fn track_refuses_the_other_robots_cnn() {
    let b = repo("models/robot-b.onnx");
    let o = zfocus(&[
        "track",
        "--sim",
        "--scene",
        "robot-a",
        "--estimator",
        "cnn",
        "--cnn-model",
        arg(&b),
        "--duration-s",
        "0.5",
        "--json",
    ]);
    assert_eq!(o.status.code(), Some(1), "{}", stdout(&o));
    let e = error_of(&o);
    assert!(
        e.contains(&format!(
            "the model {} was calibrated on the robot-b scene but these frames are of robot-a",
            b.display()
        )),
        "{e}"
    );
}

/// `demo --model models/robot-a.onnx`: refused before the first part (which moves the
/// piezo) and before the report folder is made.
#[test]
fn demo_refuses_a_pose_model_before_any_part_runs() {
    let dir = fresh_dir("demo");
    let out = dir.join("report");
    let robot = repo("models/robot-a.onnx");
    let o = zfocus(&["demo", "--model", arg(&robot), "--out", arg(&out), "--json"]);
    assert_eq!(o.status.code(), Some(2), "{}", stdout(&o));
    assert_eq!(
        error_of(&o),
        format!("--model {}: {SIZE_MISMATCH}", robot.display())
    );
    assert!(!out.exists(), "the report folder was made");
}

/// Issue 17: from a directory without models/, the installed binary's `servo` failed,
/// blaming a missing card. The shipped classifier is compiled in now: the servo runs
/// from an empty folder and brings the tip into focus; and a `--model` that does not
/// exist is named as the model.
#[test]
fn servo_runs_from_an_empty_folder_on_the_built_in_classifier() {
    let dir = fresh_dir("anywhere");
    let o = zfocus_in(
        &dir,
        &[
            "servo",
            "--sim",
            "--start-um",
            "40",
            "--roi-offset-um",
            "-14.7",
            "--json",
        ],
    );
    assert!(o.status.success(), "{} {}", stdout(&o), stderr(&o));
    let v = one_json_object(&o);
    let d = v["outcome"]["final_defocus_um"]
        .as_f64()
        .expect("final defocus");
    assert!(d.abs() <= 5.0, "tip defocus {d} um: {v}");
    assert_eq!(v["outcome"]["converged"], true, "{v}");

    let o = zfocus_in(
        &dir,
        &[
            "servo",
            "--sim",
            "--start-um",
            "40",
            "--model",
            "models/pipette-depth.onnx",
            "--json",
        ],
    );
    assert_eq!(o.status.code(), Some(2), "{}", stdout(&o));
    assert_eq!(
        error_of(&o),
        "--model models/pipette-depth.onnx: no such file (leave --model out for the built-in models/pipette-depth.onnx)"
    );
}
