//! `zfocus servo` (issue 7): the pipette's tip brought into focus with the manipulator on
//! the simulated rig, with the rig's truth as the referee: the frame budget and the final
//! error from starts across the classifier's range, the floor, the stops on a lost tip
//! and on a collapsed confidence, and the command line.

use std::path::{Path, PathBuf};

use zfocus::cnn::{BackendChoice, Classifier};
use zfocus::frames::Frame;
use zfocus::servo::{
    bench, calibrate_roi_offset, place, servo, DepthClass, DepthClassifier, ServoError,
    ServoOptions, StopReason, SIM_ROI_PEAK_OFFSET_UM,
};
use zfocus::sim::rig::{RigCamera, RigCameraConfig};
use zfocus::sim::{CameraConfig, Microscope, PipetteParams, Scene, SceneRenderer};
use zfocus::Stage as _;
use zfocus_hil_sim::{SimConfig, SimRig};

use crate::support::{one_json_object, pipette_renderer, stderr, zfocus};

/// Where the simulated rig parks the manipulator: the tip is in focus there.
const FOCUS_UM: f64 = 12_500.0;

fn model() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/pipette-depth.onnx")
}

fn classifier() -> Classifier {
    Classifier::load(&model(), BackendChoice::Tract).expect("the pipette model loads")
}

fn rig(seed: u64) -> zfocus::sim::SimSession {
    zfocus::sim::SimSession::spawn(SimConfig {
        seed,
        ..SimConfig::stepped()
    })
    .expect("rig")
}

fn config(seed: u64) -> RigCameraConfig {
    RigCameraConfig {
        focus_um: FOCUS_UM,
        fps: 10.0,
        seed,
    }
}

/// The camera on the default pipette scene, its renderer shared by the test binary.
fn camera(rig: &SimRig, seed: u64) -> RigCamera<'_> {
    RigCamera::pipette_rendered_by(rig, pipette_renderer(), config(seed)).expect("camera")
}

/// The target: from any start in -120..+120 um, |tip defocus| <= 5 um in <= 5
/// frames, never below the floor, and the piezo never moves. Six starts spread over
/// the range, the ends included, plus the demo's +110 um.
#[test]
fn the_tip_reaches_focus_within_5_um_in_5_frames_from_across_the_range() {
    let sim = rig(11);
    let rig = sim.rig();
    let mut stage = sim.stage().expect("stage");
    let mut cam = camera(rig, 11);
    let mut clf = classifier();
    let options = ServoOptions::with_floor(FOCUS_UM - 150.0);
    let piezo_before = rig.truth().piezo_nm;
    let starts = [110.0, -118.0, 72.0, -47.0, 21.0, -6.0, 119.0];
    let report = bench(
        &mut stage,
        &mut cam,
        &mut clf,
        FOCUS_UM,
        &starts,
        &options,
        |_, _| {},
    )
    .expect("bench");
    for o in &report.outcomes {
        let d0 = o.start_defocus_um.expect("truth");
        let d = o.final_defocus_um.expect("truth");
        assert!(o.converged, "from {d0:+.1} um: {:?}", o.stopped);
        assert!(d.abs() <= 5.0, "from {d0:+.1} um: ended at {d:+.2} um");
        assert!(o.frames <= 5, "from {d0:+.1} um: {} frames", o.frames);
        assert!(o.lowest_um >= o.floor_um, "from {d0:+.1} um: {o:?}");
        // The approach ends from above: the coarse moves aim above the focal plane.
        let coarse_last = o.trace.iter().rev().find(|s| s.phase == "coarse");
        if o.coarse_moves > 0 {
            let above = coarse_last.and_then(|s| s.true_defocus_um).expect("truth");
            assert!(
                above > -5.0,
                "from {d0:+.1} um: last coarse frame at {above:+.1}"
            );
        }
    }
    assert_eq!(report.successes, starts.len());
    assert_eq!(report.within_5_frames, starts.len());
    assert!(report.lowest_above_floor_um >= 0.0);
    assert_eq!(rig.truth().piezo_nm, piezo_before, "the piezo moved");
}

/// The offset calibration (the fine search from known heights) finds the simulated
/// pipette's offset near the constant the library ships.
#[test]
fn the_roi_offset_calibration_agrees_with_the_shipped_constant() {
    let sim = rig(5);
    let rig = sim.rig();
    let mut stage = sim.stage().expect("stage");
    let mut cam = camera(rig, 5);
    let options = ServoOptions::with_floor(FOCUS_UM - 150.0);
    let offset = calibrate_roi_offset(&mut stage, &mut cam, FOCUS_UM, &options).expect("offset");
    assert!(
        (offset - SIM_ROI_PEAK_OFFSET_UM).abs() <= 2.0,
        "measured {offset:.2} um, shipped {SIM_ROI_PEAK_OFFSET_UM} um"
    );
}

/// A floor 10 um below the focal plane, the tip starting 5 um above focus (the central
/// class): the fine search would need the tip some 35 um below focus, so it is refused
/// before that move, and nothing went below the floor.
#[test]
fn a_move_below_the_floor_is_refused_before_it_is_made() {
    let sim = rig(12);
    let rig = sim.rig();
    let mut stage = sim.stage().expect("stage");
    let mut cam = camera(rig, 12);
    let mut clf = classifier();
    let options = ServoOptions::with_floor(FOCUS_UM - 10.0);
    place(&mut stage, FOCUS_UM + 5.0, &options).expect("place");
    let o = servo(&mut stage, &mut cam, &mut clf, &options).expect("servo");
    assert!(!o.converged);
    match &o.stopped {
        Some(StopReason::BelowFloor { z_um, floor_um, .. }) => {
            assert!(z_um < floor_um);
            assert_eq!(*floor_um, FOCUS_UM - 10.0);
        }
        other => panic!("expected a floor stop, got {other:?}"),
    }
    assert!(o.lowest_um >= FOCUS_UM - 10.0, "{o:?}");
    let truth_um = rig.truth().manipulator_nm / 1000.0;
    assert!(truth_um >= FOCUS_UM - 10.0, "the tip is at {truth_um} um");
    // Every move here ran within 50 um of the floor: at the slow speed.
    assert!(o.travel_um > 0.0, "{o:?}");
    let status = stage.status().expect("status");
    let m = status.axis(zfocus::Axis::Manipulator).expect("manipulator");
    assert_eq!(m.speed_um_per_s, 50.0);
    // A start below the floor is refused outright.
    let err = place(&mut stage, FOCUS_UM - 11.0, &options).unwrap_err();
    assert!(err.to_string().contains("below the floor"), "{err}");
}

/// A pipette whose tip lies outside the field: the first frame stops the run, and the
/// manipulator has not moved. What the classifier says of that frame does not matter, so
/// the field need not be the classifier's: a 160 x 160 crop of the 4x camera (the same
/// optics and guard band, a 320 x 320 field instead of 960 x 960, 9 x fewer samples)
/// and a classifier that answers "30 um above focus, certain" for any frame (the real
/// one refuses a frame of another size than its training frames before anything moves).
#[test]
fn a_tip_outside_the_frame_stops_the_run_before_any_move() {
    let sim = rig(13);
    let rig = sim.rig();
    let mut stage = sim.stage().expect("stage");
    let scene = Scene::Pipette(PipetteParams {
        tip_um: [-900.0, 0.0],
        ..PipetteParams::default()
    });
    let optics = CameraConfig {
        width_px: 160,
        height_px: 160,
        ..scene.camera_config()
    };
    let renderer =
        SceneRenderer::new(scene, &Microscope::new(optics).expect("optics")).expect("renderer");
    let mut cam = RigCamera::pipette_rendered_by(rig, renderer, config(13)).expect("camera");
    let mut clf = Certain { frames: 0 };
    let options = ServoOptions::with_floor(FOCUS_UM - 150.0);
    place(&mut stage, FOCUS_UM + 30.0, &options).expect("place");
    let o = servo(&mut stage, &mut cam, &mut clf, &options).expect("servo");
    assert!(
        matches!(o.stopped, Some(StopReason::TipLost { frame: 1, .. })),
        "{:?}",
        o.stopped
    );
    assert_eq!(o.frames, 1);
    assert!(clf.frames <= 1, "{} frames classified", clf.frames);
    assert_eq!(o.travel_um, 0.0);
    assert_eq!(o.final_um, FOCUS_UM + 30.0);
}

/// A classifier that says the tip is 30 um above focus, with certainty, of any frame.
struct Certain {
    frames: usize,
}

impl DepthClassifier for Certain {
    fn depth(&mut self, _frame: &Frame) -> Result<DepthClass, ServoError> {
        self.frames += 1;
        Ok(DepthClass {
            centre_um: 30.0,
            mean_um: 30.0,
            confidence: 1.0,
            central: false,
            width_um: 10.0,
        })
    }
}

/// The real classifier, with its confidence overridden from frame `collapse_at` on.
struct Collapsing {
    inner: Classifier,
    frames: usize,
    collapse_at: usize,
}

impl DepthClassifier for Collapsing {
    fn depth(&mut self, frame: &Frame) -> Result<DepthClass, ServoError> {
        self.frames += 1;
        let mut c = self.inner.depth(frame)?;
        if self.frames >= self.collapse_at {
            c.confidence = 0.12;
        }
        Ok(c)
    }
}

/// A classifier whose confidence collapses on the second classified frame: the run
/// stops there, reports the figure, and the manipulator is left where it was.
#[test]
fn a_collapsed_confidence_stops_the_run() {
    let sim = rig(14);
    let rig = sim.rig();
    let mut stage = sim.stage().expect("stage");
    let mut cam = camera(rig, 14);
    let mut clf = Collapsing {
        inner: classifier(),
        frames: 0,
        collapse_at: 2,
    };
    let options = ServoOptions::with_floor(FOCUS_UM - 150.0);
    place(&mut stage, FOCUS_UM + 100.0, &options).expect("place");
    let o = servo(&mut stage, &mut cam, &mut clf, &options).expect("servo");
    match o.stopped {
        Some(StopReason::ConfidenceCollapsed {
            frame,
            confidence,
            min,
        }) => {
            assert_eq!(frame, 2);
            assert_eq!(confidence, 0.12);
            assert_eq!(min, 0.25);
        }
        other => panic!("expected a confidence stop, got {other:?}"),
    }
    assert_eq!(o.coarse_moves, 1);
    let status = stage.status().expect("status");
    let m = status.axis(zfocus::Axis::Manipulator).expect("manipulator");
    assert!(!m.moving);
    // The one move ran 100 um or more above the floor: at the cruise speed.
    assert_eq!(m.speed_um_per_s, 1000.0);
    // The controller rounds to its 40 nm steps.
    assert!(
        (m.target_um - o.final_um).abs() <= 0.04,
        "{} vs {}",
        m.target_um,
        o.final_um
    );
}

#[test]
fn servo_command_line_refuses_bad_input_and_reports_one_run() {
    for (args, needle) in [
        (vec!["servo", "--start-um", "10"], "--sim"),
        (vec!["servo", "--sim"], "--start-um is missing"),
        (
            vec!["servo", "--sim", "--start-um", "150"],
            "within +-120 um",
        ),
        (
            vec![
                "servo",
                "--sim",
                "--start-um",
                "-100",
                "--floor-um",
                "12450",
            ],
            "below the floor",
        ),
        (
            vec!["servo", "--sim", "--bench", "--start-um", "3"],
            "drop --start-um",
        ),
        (
            vec![
                "servo",
                "--sim",
                "--start-um",
                "3",
                "--min-confidence",
                "1.5",
            ],
            "min_confidence",
        ),
        (
            vec!["servo", "--sim", "--start-um", "3", "--roi-offset-um", "x"],
            "--roi-offset-um",
        ),
    ] {
        let out = zfocus(&args);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {}", stderr(&out));
        assert!(stderr(&out).contains(needle), "{args:?}: {}", stderr(&out));
    }
    let model = model();
    let out = zfocus(&[
        "servo",
        "--sim",
        "--start-um",
        "110",
        "--roi-offset-um",
        "-14.7",
        "--model",
        model.to_str().expect("utf-8 path"),
        "--backend",
        "tract",
        "--json",
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let v = one_json_object(&out);
    let o = &v["outcome"];
    assert_eq!(o["converged"], true, "{v}");
    assert!(
        o["final_defocus_um"].as_f64().expect("number").abs() <= 5.0,
        "{v}"
    );
    assert!(o["frames"].as_u64().expect("count") <= 5, "{v}");
    assert_eq!(v["roi_offset_measured"], false);
    assert!(v["backend"].as_str().expect("text").starts_with("tract"));
}
