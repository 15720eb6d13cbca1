//! The CNN classifiers of `models/` run through ort: preprocessing and logits equal the
//! training side's (onnxruntime in Python, `models/testdata/*.golden.json`) to 1e-4,
//! batches equal single frames, and wrong files fail at load with the reason.
//!
//! The engine is tract unless `ZFOCUS_TEST_BACKEND=onnxruntime` (CI runs these tests a
//! second time that way, in a build with `--features onnxruntime`); one engine per
//! process, so every test here uses the same one.

use std::path::{Path, PathBuf};

use serde_json::Value;
use zfocus::cnn::{BackendChoice, Classifier, CnnError};
use zfocus::frames::{Frame, FrameSource as _, ImageFolder};

use super::support::{one_json_object, stderr, zfocus, Scratch};

fn models() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../models")
}

fn backend_name() -> String {
    std::env::var("ZFOCUS_TEST_BACKEND").unwrap_or_else(|_| "tract".into())
}

fn backend() -> BackendChoice {
    match backend_name().as_str() {
        "tract" => BackendChoice::Tract,
        "onnxruntime" => BackendChoice::Onnxruntime,
        other => panic!("ZFOCUS_TEST_BACKEND={other}: tract or onnxruntime"),
    }
}

fn read(path: &Path) -> Frame {
    let mut s = ImageFolder::from_files(vec![path.to_owned()]).unwrap();
    s.next_frame().unwrap().unwrap()
}

fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol * b.abs().max(1.0)
}

/// Every golden case of `model`: the input checksums and every head's logits.
fn check_golden(model: &str) {
    let golden: Value = serde_json::from_str(
        &std::fs::read_to_string(models().join(format!("testdata/{model}.golden.json"))).unwrap(),
    )
    .unwrap();
    let tol = golden["tolerance"].as_f64().unwrap();
    assert!(tol <= 1e-4, "{tol}");
    let mut c = Classifier::load(&models().join(format!("{model}.onnx")), backend()).unwrap();
    assert_eq!(c.backend().name(), backend_name());
    let cases = golden["cases"].as_array().unwrap();
    assert!(cases.len() >= 2);
    for case in cases {
        let frame = read(
            &models()
                .join("testdata")
                .join(case["file"].as_str().unwrap()),
        );
        let input = c.preprocess(std::slice::from_ref(&frame)).unwrap();
        let sum: f64 = input.iter().map(|&v| f64::from(v)).sum();
        let sum_sq: f64 = input.iter().map(|&v| f64::from(v).powi(2)).sum();
        // The sum of a zero-mean image is ~1e-6: compare it absolutely.
        assert!(
            (sum - case["input_sum"].as_f64().unwrap()).abs() < 1e-3,
            "{case}: sum {sum}"
        );
        assert!(
            close(sum_sq, case["input_sum_sq"].as_f64().unwrap(), tol),
            "{case}: {sum_sq}"
        );
        let logits = c.logits(&input, 1).unwrap();
        let result = c.classify(&frame).unwrap();
        for ((head, got), r) in c.card().heads.iter().zip(&logits).zip(&result.heads) {
            let want: Vec<f64> = case["logits"][&head.output]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_f64().unwrap())
                .collect();
            assert_eq!(got.len(), want.len());
            for (g, w) in got.iter().zip(&want) {
                assert!(
                    close(f64::from(*g), *w, tol),
                    "{model} {}: {got:?} vs {want:?}",
                    head.output
                );
            }
            let argmax = want
                .iter()
                .enumerate()
                .fold(
                    (0, f64::NEG_INFINITY),
                    |a, (i, &v)| if v > a.1 { (i, v) } else { a },
                )
                .0;
            assert_eq!(r.class, argmax);
            assert_eq!(r.centre, head.centres[argmax]);
            assert!((r.probabilities.iter().sum::<f64>() - 1.0).abs() < 1e-9);
        }
    }
}

#[test]
fn pipette_models_match_the_training_side() {
    check_golden("pipette-depth");
    check_golden("pipette-depth-ce");
}

#[test]
fn robot_models_match_the_training_side() {
    check_golden("robot-a");
    check_golden("robot-b");
}

#[test]
fn a_batch_equals_single_frames() {
    let mut c = Classifier::load(&models().join("robot-a.onnx"), backend()).unwrap();
    let frames: Vec<Frame> = [
        "robot-a-c00_0000.png",
        "robot-a-c05_0000.png",
        "robot-a-c10_0000.png",
    ]
    .iter()
    .map(|f| read(&models().join("testdata").join(f)))
    .collect();
    let batch = c.classify_batch(&frames).unwrap();
    assert_eq!(batch.len(), 3);
    for (f, b) in frames.iter().zip(&batch) {
        let one = c.classify(f).unwrap();
        for (x, y) in one.heads.iter().zip(&b.heads) {
            assert_eq!(x.class, y.class);
            for (p, q) in x.probabilities.iter().zip(&y.probabilities) {
                assert!((p - q).abs() < 1e-5, "{p} vs {q}");
            }
        }
    }
}

fn scratch(name: &str) -> Scratch {
    Scratch::new(&format!("cnn-{name}"))
}

#[test]
fn wrong_files_fail_at_load_with_the_reason() {
    let d = scratch("wrong");
    // A text file with a valid card beside it.
    std::fs::write(d.join("text.onnx"), "this is not a model\n").unwrap();
    std::fs::copy(models().join("pipette-depth.json"), d.join("text.json")).unwrap();
    let e = Classifier::load(&d.join("text.onnx"), backend()).unwrap_err();
    assert!(matches!(e, CnnError::NotOnnx { .. }), "{e}");
    assert!(e.to_string().contains("not a loadable ONNX model"), "{e}");

    // No card.
    std::fs::copy(models().join("robot-a.onnx"), d.join("nocard.onnx")).unwrap();
    let e = Classifier::load(&d.join("nocard.onnx"), backend()).unwrap_err();
    assert!(matches!(e, CnnError::Card { .. }), "{e}");
    assert!(e.to_string().contains("nocard.json"), "{e}");

    // The robot's graph (50 x 50, four heads) under the pipette's card (100 x 100).
    std::fs::copy(models().join("robot-a.onnx"), d.join("swapped.onnx")).unwrap();
    std::fs::copy(models().join("pipette-depth.json"), d.join("swapped.json")).unwrap();
    let e = Classifier::load(&d.join("swapped.onnx"), backend()).unwrap_err();
    assert!(matches!(e, CnnError::Mismatch { .. }), "{e}");
    assert!(e.to_string().contains("[N, 1, 100, 100]"), "{e}");

    // The right shapes but a head with the wrong number of classes.
    let card = std::fs::read_to_string(models().join("pipette-depth.json")).unwrap();
    let v: Value = serde_json::from_str(&card).unwrap();
    let mut v2 = v.clone();
    v2["heads"][0]["centres"] = serde_json::json!([-60, -30, 0, 30, 60]);
    std::fs::copy(models().join("pipette-depth.onnx"), d.join("classes.onnx")).unwrap();
    std::fs::write(d.join("classes.json"), v2.to_string()).unwrap();
    let e = Classifier::load(&d.join("classes.onnx"), backend()).unwrap_err();
    assert!(e.to_string().contains("5 classes"), "{e}");
}

#[test]
fn a_frame_smaller_than_the_crop_is_refused() {
    let mut c = Classifier::load(&models().join("pipette-depth.onnx"), backend()).unwrap();
    let robot = read(&models().join("testdata/robot-a-c05_0000.png"));
    let e = c.classify(&robot).unwrap_err();
    assert!(matches!(e, CnnError::FrameTooSmall { .. }), "{e}");
    assert!(e.to_string().contains("800 x 800"), "{e}");
}

#[test]
fn classify_prints_the_backend_and_every_head() {
    let png = models().join("testdata/robot-a-c05_0000.png");
    let model = models().join("robot-a.onnx");
    let b = backend_name();
    let o = zfocus(&[
        "classify",
        "--model",
        model.to_str().unwrap(),
        "--backend",
        &b,
        "--json",
        png.to_str().unwrap(),
        png.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v = one_json_object(&o);
    assert_eq!(v["backend"], b.as_str());
    let frames = v["frames"].as_array().unwrap();
    assert_eq!(frames.len(), 2);
    let heads = frames[0]["heads"].as_array().unwrap();
    let names: Vec<&str> = heads
        .iter()
        .map(|h| h["quantity"].as_str().unwrap())
        .collect();
    assert_eq!(names, ["pitch_deg", "roll_deg", "depth_um", "yaw_deg"]);
    assert_eq!(heads[2]["probabilities"].as_array().unwrap().len(), 11);
    assert_eq!(frames[0]["heads"], frames[1]["heads"]);

    // Text mode names the backend on stderr.
    let o = zfocus(&[
        "classify",
        "--model",
        model.to_str().unwrap(),
        "--backend",
        &b,
        png.to_str().unwrap(),
    ]);
    assert!(o.status.success());
    assert!(
        stderr(&o).starts_with(&format!("backend: {b}")),
        "{}",
        stderr(&o)
    );

    // A missing model: one JSON error, exit 1.
    let o = zfocus(&[
        "classify",
        "--model",
        "/nonexistent/m.onnx",
        "--json",
        png.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(1));
    let v = one_json_object(&o);
    let e = v["error"].as_str().unwrap();
    assert!(e.contains("m.onnx") && e.contains("no such file"), "{v}");
}

#[cfg(not(feature = "onnxruntime"))]
#[test]
fn onnxruntime_without_the_feature_says_how_to_get_it() {
    let png = models().join("testdata/robot-a-c05_0000.png");
    let model = models().join("robot-a.onnx");
    let o = zfocus(&[
        "classify",
        "--model",
        model.to_str().unwrap(),
        "--backend",
        "onnxruntime",
        png.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stderr(&o).contains("--features onnxruntime"),
        "{}",
        stderr(&o)
    );
}
