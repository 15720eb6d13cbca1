//! `zfocus autofocus` (issue 7): the strategies on the simulated rig through the
//! `Stage` trait and the `Camera`, with the rig's truth as the referee, and the
//! command line. One GPR calibration per scene (a 301-frame sweep) is shared by the
//! binary. Issue 16: from starts beyond the model's calibration no strategy claims
//! focus it does not have, and the model-driven ones find focus by the widening search.

use zfocus::autofocus::{
    run, AutofocusError, BrentOptions, CoarseFineOptions, DepthEstimator, FocuserConfig,
    LockOptions, Outcome, SingleShotOptions, Strategy, ZStackOptions,
};
use zfocus::depth::DepthModel;
use zfocus::sim::rig::{RigCamera, RigCameraConfig};
use zfocus::{Axis, AxisSelect, Stage as _};
use zfocus_hil_sim::camera::Scene;
use zfocus_hil_sim::{SimConfig, SimRig};

use crate::support::{one_json_object, zfocus, Scratch};

const FOCUS_UM: f64 = 50.0;

/// The platform-a model, calibrated once for the whole test binary.
fn model() -> &'static DepthModel {
    crate::support::platform_model("platform-a")
}

/// The platform-b model, calibrated once for the whole test binary.
fn model_b() -> &'static DepthModel {
    crate::support::platform_model("platform-b")
}

fn camera(rig: &SimRig, focus_um: f64, seed: u64) -> RigCamera<'_> {
    camera_of(rig, "platform-a", focus_um, seed)
}

fn camera_of<'r>(rig: &'r SimRig, scene: &str, focus_um: f64, seed: u64) -> RigCamera<'r> {
    RigCamera::new(
        rig,
        Scene::by_name(scene).expect("scene"),
        RigCameraConfig {
            focus_um,
            fps: 50.0,
            seed,
        },
    )
    .expect("camera")
}

fn piezo_um(rig: &SimRig) -> f64 {
    rig.truth().piezo_nm / 1000.0
}

/// One run of `strategy` from `start_um` of defocus, the object in focus at `focus_um`.
fn run_from(
    start_um: f64,
    focus_um: f64,
    strategy: &Strategy,
    with_model: bool,
) -> (Result<Outcome, AutofocusError>, f64, f64) {
    let model = with_model.then(model);
    run_on(
        "platform-a",
        model,
        FocuserConfig::default(),
        start_um,
        focus_um,
        strategy,
    )
}

/// One run on `scene` with `model` (if any) and `config`.
fn run_on(
    scene: &str,
    model: Option<&DepthModel>,
    config: FocuserConfig,
    start_um: f64,
    focus_um: f64,
    strategy: &Strategy,
) -> (Result<Outcome, AutofocusError>, f64, f64) {
    let sim = zfocus::sim::SimSession::spawn(SimConfig::stepped()).expect("rig");
    let rig = sim.rig();
    let mut stage = sim.stage().expect("stage");
    let mut cam = camera_of(rig, scene, focus_um, 7);
    stage.move_to(Axis::Piezo, focus_um + start_um).unwrap();
    stage
        .wait_settled(AxisSelect::One(Axis::Piezo), 5.0)
        .unwrap();
    let estimator = model.map(|m| DepthEstimator::new(m.clone()).expect("estimator"));
    let before = piezo_um(rig);
    let r = run(&mut stage, &mut cam, estimator.as_ref(), config, strategy);
    let after = piezo_um(rig);
    (r, before, after)
}

#[test]
fn single_shot_reaches_focus_in_two_frames_from_either_side() {
    for start in [2.0, -2.5] {
        let (r, before, after) = run_from(
            start,
            FOCUS_UM,
            &Strategy::SingleShot(SingleShotOptions::default()),
            true,
        );
        let o = r.expect("single-shot");
        let d = o.final_defocus_um.expect("truth");
        // Issue 7: |d| <= 0.1 um in <= 2 frames from |d0| <= 3 um (3 allowed here).
        assert!(d.abs() <= 0.1, "from {start}: ended {d} um off: {o:?}");
        assert!(o.frames <= 3, "from {start}: {} frames", o.frames);
        assert!(o.converged);
        // The sign: +2 um of defocus (object beyond the focal plane) moves the piezo
        // down by about 2 um, -2.5 um moves it up by about 2.5 um.
        assert!(
            ((after - before) + start).abs() < 0.15,
            "from {start}: piezo {before} -> {after}"
        );
        assert!((o.travel_um - start.abs()).abs() < 0.2, "{o:?}");
        assert!(
            !o.closing_frame,
            "the verifying frame is at the final position"
        );
    }
}

#[test]
fn brent_converges_within_its_tolerance() {
    let opts = BrentOptions::default();
    let (r, _, _) = run_from(1.5, FOCUS_UM, &Strategy::Brent(opts), false);
    let o = r.expect("brent");
    assert!(o.converged, "{:?}", o.details);
    let d = o.final_defocus_um.expect("truth");
    // Within the 1 um tolerance of focus (the laplacian_variance peak of platform-a
    // lies about 0.3 um beyond the focal plane).
    assert!(
        d.abs() <= opts.tolerance_um,
        "ended {d} um off: {:?}",
        o.details
    );
    assert!(
        (2..=30).contains(&o.frames),
        "{} frames: {:?}",
        o.frames,
        o.details
    );
    // Every frame was inside the searched interval.
    for s in &o.trace {
        assert!((s.z_um - (FOCUS_UM + 1.5)).abs() <= 5.0 + 1e-9, "{s:?}");
    }
}

#[test]
fn zstack_takes_its_frames_and_moves_to_the_fitted_peak() {
    let (r, _, _) = run_from(
        -1.0,
        FOCUS_UM,
        &Strategy::ZStack(ZStackOptions::default()),
        false,
    );
    let o = r.expect("zstack");
    assert_eq!(o.frames, 21);
    assert!(o.converged, "{:?}", o.details);
    let d = o.final_defocus_um.expect("truth");
    assert!(d.abs() <= 0.5, "ended {d} um off: {:?}", o.details);
    // It ends with a move to the fit's peak, so the score needs one closing frame.
    assert!(o.closing_frame);
}

#[test]
fn a_search_outside_the_stage_range_is_refused_before_any_motion() {
    // The object in focus 3 um above the piezo's lower limit: a 10 um z-stack from
    // 1 um off would need -3..7 um.
    let (r, before, after) = run_from(1.0, 3.0, &Strategy::ZStack(ZStackOptions::default()), false);
    let e = r.expect_err("out of range");
    assert!(matches!(e, AutofocusError::OutOfRange { .. }), "{e}");
    let msg = e.to_string();
    assert!(msg.contains("-1.000..=9.000 um"), "{msg}");
    assert!(msg.contains("0.000..=100.000 um"), "{msg}");
    assert!(msg.contains("refused before moving"), "{msg}");
    assert!((after - before).abs() < 1e-6, "moved {before} -> {after}");
}

#[test]
fn the_lock_brings_the_object_into_focus_and_says_when() {
    let (r, _, _) = run_from(1.0, FOCUS_UM, &Strategy::Lock(LockOptions::default()), true);
    let o = r.expect("lock");
    assert!(o.converged, "{:?}", o.details);
    assert_eq!(o.details["phase"], "locked");
    assert!(o.frames <= 15, "{} frames", o.frames);
    let d = o.final_defocus_um.expect("truth");
    assert!(d.abs() <= 0.1, "ended {d} um off");
}

/// Issue 16, the table's rows: platform-a from +4, +8, -8 and platform-b from +4, +5 (the
/// starts that used to end in a false "converged" or a 45 um runaway), every strategy.
/// None claims success it does not have; single-shot and lock find focus by the widening
/// search; nothing travels far beyond what the search needs.
#[test]
fn issue_16_no_strategy_claims_focus_it_does_not_have() {
    let strategies = [
        Strategy::SingleShot(SingleShotOptions::default()),
        Strategy::Lock(LockOptions::default()),
        Strategy::ZStack(ZStackOptions::default()),
        Strategy::Brent(BrentOptions::default()),
        Strategy::CoarseFine(CoarseFineOptions::default()),
    ];
    for (scene, model, start) in [
        ("platform-a", model(), 4.0),
        ("platform-a", model(), 8.0),
        ("platform-a", model(), -8.0),
        ("platform-b", model_b(), 4.0),
        ("platform-b", model_b(), 5.0),
    ] {
        for s in &strategies {
            let cfg = FocuserConfig::default();
            let (r, _, after) = run_on(scene, Some(model), cfg, start, FOCUS_UM, s);
            let o = r.unwrap_or_else(|e| panic!("{scene} {start} {}: {e}", s.name()));
            let d = o.final_defocus_um.expect("truth");
            let what = format!("{scene} from {start:+} um, {}: ended {d:+.4} um", s.name());
            if o.converged {
                assert!(d.abs() <= 0.1, "false success: {what}: {:?}", o.details);
                assert_eq!(o.verified, Some(true), "{what}");
            }
            if matches!(s, Strategy::SingleShot(_) | Strategy::Lock(_)) {
                assert!(o.converged, "{what}: {:?} {:?}", o.blind, o.details);
                assert!(d.abs() <= 0.05, "{what}");
            }
            // No runaway: the search steps 2.4 um at a time and stops at the first frame
            // in range, and a pass then reaches no farther than its own span (coarse-fine's
            // climbs 8.2 um, the stacks 5 um).
            let span = match s {
                Strategy::CoarseFine(_) => 8.2,
                Strategy::ZStack(_) | Strategy::Brent(_) => 5.0,
                _ => 0.0,
            };
            assert!(
                (after - FOCUS_UM).abs() <= start.abs() + 2.5 + span,
                "{what}: piezo at {after}"
            );
            assert!(o.travel_um < 150.0, "{what}: travel {}", o.travel_um);
        }
    }
}

/// Issue 16: without the widening search (`search_um` 0) a start beyond the model's
/// calibration is an honest failure: no success, the reason, and no move made on an
/// estimate the model could not vouch for.
#[test]
fn issue_16_a_model_that_cannot_see_stops_and_says_so() {
    let cfg = FocuserConfig {
        search_um: 0.0,
        ..FocuserConfig::default()
    };
    for s in [
        Strategy::SingleShot(SingleShotOptions::default()),
        Strategy::Lock(LockOptions::default()),
    ] {
        let (r, before, after) = run_on("platform-a", Some(model()), cfg, 8.0, FOCUS_UM, &s);
        let o = r.expect("a run");
        assert!(!o.converged, "{}: {o:?}", s.name());
        let why = o.blind.as_deref().expect("the reason");
        assert!(
            why.contains("no frame within the depth model's calibration"),
            "{why}"
        );
        assert_eq!(o.final_in_range, Some(false));
        assert!(
            (after - before).abs() < 1e-6,
            "{}: moved {before} -> {after}",
            s.name()
        );
        assert_eq!(o.travel_um, 0.0);
    }
}

/// Issue 16, target: single-shot from +-3 um, the edge of the calibration, in at most
/// two frames (one to estimate, one to verify), from 20 starts.
#[test]
fn issue_16_single_shot_from_the_edge_of_its_calibration_takes_two_frames() {
    let sim = zfocus::sim::SimSession::spawn(SimConfig::stepped()).expect("rig");
    let rig = sim.rig();
    let mut stage = sim.stage().expect("stage");
    let mut cam = camera(rig, FOCUS_UM, 17);
    let estimator = DepthEstimator::new(model().clone()).expect("estimator");
    for i in 0..20 {
        let start = if i % 2 == 0 { 3.0 } else { -3.0 } * (1.0 - 0.005 * f64::from(i / 2));
        stage.move_to(Axis::Piezo, FOCUS_UM + start).unwrap();
        stage
            .wait_settled(AxisSelect::One(Axis::Piezo), 5.0)
            .unwrap();
        let o = run(
            &mut stage,
            &mut cam,
            Some(&estimator),
            FocuserConfig::default(),
            &Strategy::SingleShot(SingleShotOptions::default()),
        )
        .expect("single-shot");
        let d = o.final_defocus_um.expect("truth");
        assert!(
            o.converged && d.abs() <= 0.1,
            "from {start}: {d} {:?}",
            o.details
        );
        assert!(
            o.frames <= 2,
            "from {start}: {} frames {:?}",
            o.frames,
            o.trace
        );
    }
}

/// A model calibrated on 128 x 128 frames is refused on the 256 x 256 rig at the first
/// frame, before anything moves (it used to report success 2 um off).
#[test]
fn a_model_of_another_frame_size_is_refused_before_any_motion() {
    let small = model().clone().with_frame_size(128, 128);
    let (r, before, after) = run_on(
        "platform-a",
        Some(&small),
        FocuserConfig::default(),
        2.0,
        FOCUS_UM,
        &Strategy::SingleShot(SingleShotOptions::default()),
    );
    let e = r.expect_err("frame size");
    assert!(e.to_string().contains("128"), "{e}");
    assert!((after - before).abs() < 1e-6, "moved {before} -> {after}");
}

#[test]
fn strategies_that_need_a_model_say_so() {
    let (r, before, after) = run_from(
        1.0,
        FOCUS_UM,
        &Strategy::SingleShot(SingleShotOptions::default()),
        false,
    );
    let e = r.expect_err("no model");
    assert!(e.to_string().contains("needs a GPR depth model"), "{e}");
    assert_eq!(before, after);
}

#[test]
fn the_command_line_runs_single_shot_and_prints_one_json_object() {
    let dir = Scratch::new("af");
    let path = dir.join("model.json");
    std::fs::write(&path, model().to_json().unwrap()).unwrap();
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
        path.to_str().unwrap(),
        "--json",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stdout));
    let v = one_json_object(&o);
    let out = &v["outcome"];
    assert_eq!(out["strategy"], "single-shot");
    assert!(out["frames"].as_u64().unwrap() <= 3, "{v}");
    assert!(
        out["final_defocus_um"].as_f64().unwrap().abs() <= 0.1,
        "{v}"
    );
    for key in ["travel_um", "elapsed_s", "wall_s", "final_score"] {
        assert!(out[key].is_number(), "{key}: {v}");
    }
}

#[test]
fn the_command_line_refuses_bad_input_with_a_reason() {
    for (args, needle) in [
        (
            &["autofocus", "--sim", "--start-um", "1", "--json"][..],
            "--strategy is missing",
        ),
        (
            &["autofocus", "--sim", "--strategy", "brent", "--json"][..],
            "--start-um is missing",
        ),
        (
            &[
                "autofocus",
                "--start-um",
                "1",
                "--strategy",
                "brent",
                "--json",
            ][..],
            "autofocus needs a rig: --sim (the simulated one) or --port PATH --camera gige[:ID]",
        ),
        (
            &[
                "autofocus",
                "--sim",
                "--start-um",
                "1",
                "--strategy",
                "brent",
                "--measure",
                "sharpness",
                "--json",
            ][..],
            "unknown focus measure `sharpness`",
        ),
        (
            &["autofocus", "--sim", "--bench", "--start-um", "1", "--json"][..],
            "drop --start-um and --strategy",
        ),
        (
            &[
                "autofocus",
                "--sim",
                "--start-um",
                "1",
                "--strategy",
                "zstack",
                "--range-um",
                "-2",
                "--json",
            ][..],
            "--range-um -2 must be a positive",
        ),
        // Issue 16: a start the widening search cannot reach is refused up front, with
        // the capture range in the message.
        (
            &[
                "autofocus",
                "--sim",
                "--start-um",
                "12",
                "--strategy",
                "lock",
                "--search-um",
                "5",
                "--json",
            ][..],
            "outside the capture range +-8 um",
        ),
        (
            &[
                "autofocus",
                "--sim",
                "--start-um",
                "1",
                "--strategy",
                "lock",
                "--search-um",
                "-1",
                "--json",
            ][..],
            "--search-um -1 must be in 0..=100 um",
        ),
    ] {
        let o = zfocus(args);
        assert_eq!(o.status.code(), Some(2), "{args:?}");
        let v = one_json_object(&o);
        let e = v["error"].as_str().unwrap();
        assert!(e.contains(needle), "{args:?}: {e}");
    }
    let o = zfocus(&["autofocus", "--help"]);
    assert!(o.status.success());
    let help = String::from_utf8_lossy(&o.stdout);
    assert!(help
        .contains("zfocus autofocus --sim --scene platform-a --start-um 2 --strategy single-shot"));
    assert!(help.contains("Knowing its limits"), "{help}");
}
