//! `zfocus track --port PATH --camera gige[:ID]`: the same loop on a controller behind a
//! serial port with a live GenICam camera (the `genicam` build); or, with `--piezo
//! pi-gcs:PATH` instead of `--port`, on a vendor piezo controller with the filter and the
//! lock in the host. Nothing is simulated
//! here: the object moves as it does, the frames come from the camera, the truth is
//! unknown, so the figures are what the camera saw (the estimated residual under the
//! lock) and what the link and the stream did (latency from exposure to the measurement
//! leaving the host, frames lost, incomplete, skipped).

use anyhow::bail;

use super::TrackArgs;
use crate::cli::common::genicam::gige_id;

/// Checks a `--port` run's arguments before anything is opened.
pub(super) fn validate(a: &TrackArgs) -> anyhow::Result<()> {
    let Some(camera) = a.rig.camera.as_deref() else {
        bail!("track --port needs --camera gige[:ID]: the live camera that sees the object (see `zfocus camera list`)");
    };
    if let Some((piezo, _)) = vendor(a)? {
        if piezo.is_none() {
            bail!("track follows the object with the piezo: --piezo pi-gcs:PATH is needed");
        }
        if super::offload_tuning(a)?.is_some() {
            bail!("--offload-band-um hands the piezo's travel to the manipulator beside a zfocus controller's lock; the host's lock on vendor controllers does not offload");
        }
        crate::cli::common::trace::requested_tuning(a.process_noise, &a.filter_model, a.lock)?;
    }
    gige_id(camera)?;
    if !a.scene.starts_with("platform") {
        bail!("--scene {}: track --port follows the platforms (one GPR model); the robots' pose models need the simulated rig for now", a.scene);
    }
    if a.estimator != crate::cli::common::estimator::EstimatorArg::Gpr || a.cnn.compare {
        bail!("track --port runs the GPR estimator (--estimator gpr, no --compare)");
    }
    if a.model.is_none() {
        bail!(
            "track --port needs --model FILE: a GPR calibrated on this camera with the object \
             still, e.g. `zfocus calibrate --port {} --camera {camera} --out model.json` \
             (or, for the simulated rig's served camera, `zfocus calibrate --sim --scene {}`)",
            a.rig.port.as_deref().unwrap_or("PATH"),
            a.scene
        );
    }
    if a.corrupt != 0.0 {
        bail!("--corrupt injects faults into the simulated rig's link; on --port the link is real");
    }
    super::offload_tuning(a)?;
    for (flag, v) in [("--duration-s", a.duration_s), ("--fps", a.fps)] {
        if !(v.is_finite() && v > 0.0) {
            bail!("{flag} {v} must be a positive number");
        }
    }
    if a.duration_s * a.fps > 1_000_000.0 {
        bail!(
            "{} frames is too many: shorten --duration-s or lower --fps",
            a.duration_s * a.fps
        );
    }
    let mut outputs = zfocus::outfile::Outputs::new(a.force).inputs(a.model.as_deref());
    if let Some(out) = &a.out {
        outputs.check_file(out)?;
    }
    if a.report.is_some() {
        bail!("--report plots the truth; on --port there is none: write --out CSV instead");
    }
    #[cfg(not(feature = "genicam"))]
    bail!(crate::cli::common::genicam::NOT_BUILT);
    #[cfg(feature = "genicam")]
    {
        crate::cli::common::genicam::settings(&a.rig.genicam, a.rig.genicam.frame_rate(a.fps))?;
        Ok(())
    }
}

#[cfg(not(feature = "genicam"))]
pub(super) fn run(_: &TrackArgs) -> anyhow::Result<()> {
    bail!(crate::cli::common::genicam::NOT_BUILT)
}

/// The vendor controllers `--piezo`/`--manipulator` name, if any.
type VendorSpecs = (
    Option<zfocus::composite::DeviceSpec>,
    Option<zfocus::composite::DeviceSpec>,
);

fn vendor(a: &TrackArgs) -> anyhow::Result<Option<VendorSpecs>> {
    Ok(
        match crate::cli::stage::config::vendor_target(
            a.rig.piezo.as_deref(),
            a.rig.manipulator.as_deref(),
        )? {
            Some(crate::cli::stage::config::Target::Vendor { piezo, manipulator }) => {
                Some((piezo, manipulator))
            }
            _ => None,
        },
    )
}

#[cfg(feature = "genicam")]
use zfocus::latency::spread;

#[cfg(feature = "genicam")]
pub(super) fn run(a: &TrackArgs) -> anyhow::Result<()> {
    use anyhow::Context as _;
    use zfocus::calibrate::Region;
    use zfocus::depth::ModelSet;
    use zfocus::hybrid::{Estimator, EstimatorConfig, HybridEstimator, SigmaScale};

    let port = a.rig.port.as_deref().unwrap_or_default();
    let id = gige_id(a.rig.camera.as_deref().unwrap_or("gige"))?;
    let settings =
        crate::cli::common::genicam::settings(&a.rig.genicam, a.rig.genicam.frame_rate(a.fps))?;
    let model = super::platform_model(a)?;
    let sigma_cfg = SigmaScale::parse(a.sigma_scale())?;
    let sigma_scale = sigma_cfg.for_model(&model);
    let mut set = ModelSet::new();
    set.insert("platform", model)?;
    let frames = (a.duration_s * a.fps).round() as usize;
    let est = HybridEstimator::new(
        EstimatorConfig {
            estimators: vec![Estimator::Gpr],
            cnn_depth: a.cnn.cnn_depth.into(),
            sigma_scale: sigma_cfg,
            increment_sigma_scale: a.cnn.increment_sigma_scale,
            increment_gate: a.cnn.increment_gate.0,
            gpr_pose: Some("platform".into()),
            region: Region::Whole,
        },
        None,
        super::prepare(set, frames >= 1000)?,
        None,
    )?;
    let tuning =
        crate::cli::common::trace::requested_tuning(a.process_noise, &a.filter_model, a.lock)?;
    match vendor(a)? {
        None => {
            let config = zfocus::LinkConfig {
                busy_poll: std::time::Duration::from_micros(a.busy_poll_us.into()),
                ..zfocus::LinkConfig::default()
            };
            let link = zfocus::Link::open_with(port, config)
                .with_context(|| format!("cannot open {port}"))?;
            let mut stage = zfocus::SerialStage::new(link);
            if let Some(t) = tuning {
                stage.set_filter_tuning(t)?;
            }
            if let Some(t) = super::offload_tuning(a)? {
                stage.set_lock_tuning(t)?;
            }
            run_on(a, id, settings, est, sigma_scale, frames, &mut stage, port)
        }
        Some((piezo, manipulator)) => {
            let mut stage =
                zfocus::composite::CompositeStage::open(piezo.as_ref(), manipulator.as_ref())
                    .context("cannot open the vendor controllers")?;
            if let Some(t) = tuning {
                stage.set_filter_tuning(t)?;
            }
            let on = stage.describe();
            run_on(a, id, settings, est, sigma_scale, frames, &mut stage, &on)
        }
    }
}

/// The run on an open stage (a zfocus controller, or vendor controllers with the loop in
/// the host), once the estimator is ready.
#[cfg(feature = "genicam")]
#[allow(clippy::too_many_arguments)]
fn run_on<S: zfocus::track::TrackStage>(
    a: &TrackArgs,
    id: Option<String>,
    settings: zfocus::camera::genicam::GenicamSettings,
    mut est: zfocus::hybrid::HybridEstimator,
    sigma_scale: f64,
    frames: usize,
    stage: &mut S,
    port: &str,
) -> anyhow::Result<()> {
    use anyhow::Context as _;
    use serde_json::json;
    use zfocus::camera::genicam::GenicamCamera;
    use zfocus::camera::Camera as _;
    use zfocus::hybrid::Estimator;
    use zfocus::track::TrackOptions;
    // Ctrl-C and SIGTERM: the loop ends at its next step and stops what it started.
    let _critical = zfocus::interrupt::Critical::enter();
    let mut camera = GenicamCamera::open(id.as_deref(), &settings)?;
    crate::cli::common::genicam::check_bit_depth(
        &camera,
        est.models().get("platform")?.frame_bit_depth(),
        a.json,
    )?;
    let spec = camera
        .frame_spec()
        .context("the camera gave no frame size")?;
    est.check_fits(&spec)
        .context("the model does not suit this camera's frames")?;
    let sync_s = camera
        .sync_controller(stage, 32)
        .context("cannot put the controller's clock on the host's")?;
    if !a.json {
        eprintln!(
            "note: on --port the object moves as it does; --trajectory, --amplitude-um, \
             --period-s, --drift-um-per-s and --start-um describe the simulated one and are \
             not used (the served simulated camera takes its motion from `zfocus-sim serve`)"
        );
    }
    let started = std::time::Instant::now();
    // --latency: the host's stages; a real controller's are inside the link's wait.
    let mut timed = Vec::with_capacity(if a.latency { frames } else { 0 });
    let tracked = zfocus::track::track_with(
        stage,
        &mut camera,
        &mut est,
        &TrackOptions {
            estimator: Estimator::Gpr,
            frames,
            lock_target_um: a.lock.then_some(a.target_um),
            latency: std::time::Duration::ZERO,
            keep_estimates: false,
        },
        |step| {
            if a.latency {
                timed.push((step.timings, None));
            }
        },
    );
    let latency = a
        .latency
        .then(|| zfocus::latency::LatencyReport::new(&timed));
    let wall_s = started.elapsed().as_secs_f64();
    camera.stop();
    let counters = camera.counters();
    let tracked = tracked.with_context(|| {
        format!(
            "the run stopped (stream: {} complete, {} incomplete, {} never arrived)",
            counters.complete, counters.incomplete, counters.missed
        )
    })?;
    let latency_ms: Vec<f64> = tracked.rows.iter().map(|r| r.latency_s * 1e3).collect();
    let [lat_median, lat_p99, lat_max] = spread(&latency_ms);
    let fs = &tracked.final_state;
    let residual = a
        .lock
        .then(|| tracked.estimated_lock_residual_um(a.target_um))
        .filter(|v| v.is_finite());
    if let Some(out) = &a.out {
        use std::fmt::Write as _;
        let mut s = String::from(
            "frame,time_s,raw_um,raw_sigma_um,fused_um,fused_sigma_um,status,lock,latency_ms\n",
        );
        for r in &tracked.rows {
            let _ = writeln!(
                s,
                "{},{},{},{},{},{},{},{},{}",
                r.frame,
                r.time_s,
                r.raw_um,
                r.raw_sigma_um,
                super::opt(r.fused_um),
                super::opt(r.fused_sigma_um),
                r.status,
                r.lock,
                r.latency_s * 1e3
            );
        }
        crate::cli::common::write_file(out, &s)?;
    }
    let rate = tracked.rows.len() as f64 / wall_s.max(1e-9);
    if a.json {
        println!(
            "{}",
            json!({
                "port": port,
                "loop": stage.loop_location(),
                "camera": a.rig.camera,
                "scene": a.scene,
                "lock": a.lock,
                "frames": tracked.rows.len(),
                "frames_per_s": rate,
                "wall_s": wall_s,
                "truth": serde_json::Value::Null,
                "lock_estimated_rms_residual_um": residual,
                "frames_to_lock": tracked.frames_to_lock,
                "lock_losses": a.lock.then_some(tracked.lock_losses),
                "lost_reasons": tracked.lost_reasons,
                "accepted": fs.accepted,
                "outliers": fs.outliers,
                "invalid": fs.invalid,
                "sigma_scale": sigma_scale,
                "latency_ms": {"median": lat_median, "p99": lat_p99, "max": lat_max},
                "latency": latency,
                "clock_sync_round_trip_ms": sync_s * 1e3,
                "clock_exchanges_during_run": tracked.clock_exchanges,
                "stream": counters,
                "out": a.out,
            })
        );
    } else {
        println!(
            "{} frames in {wall_s:.1} s ({rate:.1} frames/s) from {} on {port} (filter and lock in the {})",
            tracked.rows.len(),
            a.rig.camera.as_deref().unwrap_or("gige"),
            stage.loop_location()
        );
        if a.lock {
            match residual {
                Some(r) => println!(
                    "lock: estimated RMS residual {r:.4} um after {} frames to lock, {} losses",
                    tracked.frames_to_lock.unwrap_or(0),
                    tracked.lock_losses
                ),
                None => println!("lock: never locked ({} losses)", tracked.lock_losses),
            }
        }
        println!(
            "filter: {} accepted, {} outliers, {} invalid; exposure to measurement sent: median {lat_median:.2} ms, p99 {lat_p99:.2} ms, max {lat_max:.2} ms",
            fs.accepted, fs.outliers, fs.invalid
        );
        println!(
            "stream: {} complete, {} incomplete dropped, {} never arrived, {} skipped (exposed while the loop was busy)",
            counters.complete, counters.incomplete, counters.missed, counters.skipped
        );
        if let Some(l) = &latency {
            println!("latency, frame available -> the controller's answer, per stage (the controller's own stages are inside `link`):");
            println!("{}", l.table());
        }
    }
    Ok(())
}
