//! The loops as a library: calibrate a depth model on the simulated rig with the
//! calibration sweep, then track a drifting platform with the focus lock on, through the
//! same `SerialStage` and camera seam that hardware uses. Everything here is what
//! `zfocus calibrate --sim` and `zfocus track --sim --lock` do, without the command line.
//!
//! `cargo run --release -p zfocus --example library_loops`

use std::time::Duration;

use zfocus::calibrate::{fit_swept, sweep, CalibrateOptions, Label, Region, SweepPlan};
use zfocus::depth::{FeatureChoice, ModelSet};
use zfocus::hybrid::{CnnDepth, Estimator, EstimatorConfig, HybridEstimator, SigmaScale};
use zfocus::sim::camera::{renderer_for, Mount, RigStage, SimCamera, SimCameraConfig};
use zfocus::sim::{Scene, SimSession, Trajectory};
use zfocus::track::{track, TrackOptions};
use zfocus::{Axis, Stage as _};

fn camera<'r>(
    sim: &'r SimSession,
    object: Trajectory,
    frames: Option<usize>,
    fps: f64,
) -> anyhow::Result<SimCamera<RigStage<'r>>> {
    Ok(SimCamera::new(
        renderer_for(Scene::by_name("platform-a")?)?,
        RigStage::new(sim.rig()),
        SimCameraConfig {
            object,
            focal_plane_z_um: 50.0,
            mount: Mount::Piezo,
            pose: None,
            fps,
            frames,
            seed: 7,
        },
    ))
}

fn main() -> anyhow::Result<()> {
    // One rig, on the stepped clock: every wait runs the simulation.
    let sim = SimSession::stepped()?;
    let mut stage = sim.stage()?;

    // 1. The calibration sweep: +-3 um around focus in 20 nm steps, each frame
    //    labelled with its true defocus, then a GPR on all nine focus measures.
    let mut plan = SweepPlan::symmetric(Axis::Piezo, 50.0, 3.0, 0.02)?;
    plan.label = Label::Truth;
    let swept = {
        let mut cam = camera(&sim, Trajectory::Static { z_um: 0.0 }, None, 1000.0)?;
        sweep(&mut stage, &mut cam, &plan, |_| ())?
    };
    let cal = fit_swept(
        &swept,
        Region::Whole,
        true,
        &CalibrateOptions {
            features: FeatureChoice::All,
            scene: Some("platform-a".into()),
            ..CalibrateOptions::default()
        },
        |_| (),
    )?;
    let s = cal.summary();
    println!(
        "calibrated on {} frames: {}-fold CV RMSE {:.4} um",
        swept.frames.len(),
        s.folds,
        s.cv_rmse_um.unwrap_or(f64::NAN)
    );

    // 2. Track a platform drifting +-1 um (a 10 s sine) for 10 s at 50 frames/s, the
    //    lock holding it at focus.
    let mut set = ModelSet::new();
    set.insert("platform", cal.model)?;
    let mut est = HybridEstimator::new(
        EstimatorConfig {
            estimators: vec![Estimator::Gpr],
            cnn_depth: CnnDepth::Level,
            sigma_scale: SigmaScale::Auto,
            increment_sigma_scale: 1.0,
            increment_gate: None,
            gpr_pose: Some("platform".into()),
            region: Region::Whole,
        },
        None,
        set,
        None,
    )?;
    stage.move_to(Axis::Piezo, 50.0)?;
    stage.pause(Duration::from_millis(200))?;
    let drift = Trajectory::Sine {
        center_um: 0.0,
        amplitude_um: 1.0,
        period_s: 10.0,
    };
    let mut cam = camera(&sim, drift, Some(500), 50.0)?;
    let run = track(
        &mut stage,
        &mut cam,
        &mut est,
        &TrackOptions {
            estimator: Estimator::Gpr,
            frames: 500,
            lock_target_um: Some(0.0),
            latency: Duration::from_millis(2),
            keep_estimates: false,
        },
    )?;
    println!(
        "tracked {} frames: raw RMSE {:.4} um, fused {:.4} um; locked after {} frames, \
         residual defocus RMS {:.4} um, {} losses of lock",
        run.rows.len(),
        run.raw_rmse_um(),
        run.fused_rmse_um().unwrap_or(f64::NAN),
        run.frames_to_lock.map_or("no".into(), |f| f.to_string()),
        run.lock_residual_um(0.0),
        run.lock_losses
    );
    Ok(())
}
