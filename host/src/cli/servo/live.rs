//! `zfocus servo --port PATH --camera gige[:ID] --floor-um Z --roi-offset-um X`: the
//! pipette servo on a controller behind a serial port with a live GenICam camera (the
//! `genicam` build), from where the manipulator is. The servo is the library's
//! ([`zfocus::servo::servo`]); the tip's true defocus is unknown here, so success is the
//! servo's own rule (the verifying frame in the central class) and the true defocus is
//! reported as unknown. With `--manipulator mp285:PATH|mpc200:PATH` instead of `--port`
//! the manipulator is a Sutter controller driven from the host.

use anyhow::bail;

use super::ServoArgs;
use crate::cli::common::genicam::gige_id;

/// A `--port` run, validated.
#[cfg_attr(not(feature = "genicam"), allow(dead_code))]
pub struct Live {
    port: String,
    /// A Sutter controller (`--manipulator`) instead of a zfocus one on `port`.
    manipulator: Option<zfocus::composite::DeviceSpec>,
    camera: Option<String>,
    settings: crate::cli::common::genicam::GenicamArgs,
    fps: Option<f64>,
}

/// Checks a `--port` run's arguments before anything is opened: the floor and the
/// region offset must be given (the simulated rig's defaults come from its known focus).
pub fn validate(a: &ServoArgs) -> anyhow::Result<Live> {
    let manipulator = match crate::cli::stage::config::vendor_target(
        a.rig.piezo.as_deref(),
        a.rig.manipulator.as_deref(),
    )? {
        // The piezo was dropped (refused on the command line, ignored from a rig file).
        Some(crate::cli::stage::config::Target::Vendor { manipulator, .. }) => manipulator,
        _ => None,
    };
    let port = match &manipulator {
        Some(m) => m.to_string(),
        None => a.rig.port.clone().unwrap_or_default(),
    };
    let Some(camera) = a.rig.camera.as_deref() else {
        bail!("servo --port needs --camera gige[:ID]: the live camera that sees the pipette (see `zfocus camera list`)");
    };
    let camera = gige_id(camera)?;
    if a.floor_um.is_none() {
        bail!("servo --port needs --floor-um Z: the lowest manipulator position the tip may reach (the dish bottom, with a margin), um; nothing moves below it");
    }
    if a.roi_offset_um == "auto" {
        bail!(
            "servo --port needs --roi-offset-um UM: the tip defocus at which the tip region is \
             sharpest (`auto` measures it from known heights about a known focus, which only \
             the simulated rig has; the simulated pipette's is about -14.7 um)"
        );
    }
    if a.start_um.is_some() {
        bail!("--start-um places the simulated tip; on --port the servo starts where the manipulator is");
    }
    if a.run.bench {
        bail!("--bench scores the servo against the simulated rig's true tip defocus; on --port there is none");
    }
    let live = Live {
        port,
        manipulator,
        camera,
        settings: a.rig.genicam.clone(),
        fps: a.fps,
    };
    #[cfg(not(feature = "genicam"))]
    {
        let _ = live;
        bail!(crate::cli::common::genicam::NOT_BUILT)
    }
    #[cfg(feature = "genicam")]
    {
        crate::cli::common::genicam::settings(&a.rig.genicam, a.fps)?;
        Ok(live)
    }
}

#[cfg(not(feature = "genicam"))]
pub fn execute(_: &super::Config, _: &Live) -> anyhow::Result<bool> {
    bail!(crate::cli::common::genicam::NOT_BUILT)
}

/// Runs the servo once; `Ok(false)` when it stopped short of focus (exit code 1).
#[cfg(feature = "genicam")]
pub fn execute(c: &super::Config, live: &Live) -> anyhow::Result<bool> {
    use anyhow::Context as _;
    use zfocus::cnn::Classifier;

    let settings = crate::cli::common::genicam::settings(&live.settings, live.fps)?;
    let classifier = Classifier::load_from(&c.model, c.backend)
        .with_context(|| format!("cannot load the depth classifier {}", c.model))?;
    let port = &live.port;
    match &live.manipulator {
        None => {
            let mut stage =
                zfocus::SerialStage::open(port).with_context(|| format!("cannot open {port}"))?;
            let rig = format!("the controller on {port}");
            execute_on(c, live, settings, classifier, &mut stage, &rig)
        }
        Some(m) => {
            let mut stage = zfocus::composite::CompositeStage::open(None, Some(m))
                .with_context(|| format!("cannot open {port}"))?;
            let rig = format!("vendor controller {m} (the loop runs in the host)");
            execute_on(c, live, settings, classifier, &mut stage, &rig)
        }
    }
}

/// The run on an open stage: a zfocus controller, or a vendor manipulator controller.
#[cfg(feature = "genicam")]
fn execute_on<S: zfocus::stage::StageSession>(
    c: &super::Config,
    live: &Live,
    settings: zfocus::camera::genicam::GenicamSettings,
    mut classifier: zfocus::cnn::Classifier,
    stage: &mut S,
    rig: &str,
) -> anyhow::Result<bool> {
    use anyhow::Context as _;
    use zfocus::camera::genicam::GenicamCamera;
    use zfocus::servo::check_classifier;
    use zfocus::Axis;

    let port = &live.port;
    let status = stage.status()?;
    let m = status
        .axis(Axis::Manipulator)
        .context("the controller has no manipulator axis")?;
    if !m.homed {
        bail!("the manipulator is not homed: home it first (`zfocus stage --port {port} home --axis manipulator`)");
    }
    if m.moving {
        bail!(
            "the manipulator is moving ({:.2} um towards {:.2} um): the servo starts from rest",
            m.position_um,
            m.target_um
        );
    }
    let options = c.plan.options;
    if m.target_um < options.floor_um {
        bail!(
            "the manipulator is at {:.2} um, below --floor-um {:.2}: raise the tip above the floor first",
            m.target_um,
            options.floor_um
        );
    }
    let mut camera = GenicamCamera::open(live.camera.as_deref(), &settings)?;
    check_classifier(&camera, &classifier)
        .with_context(|| format!("the depth classifier {}", c.model))?;
    // Ctrl-C, SIGTERM or a failed step: the manipulator stops (common::stopping).
    let _critical = zfocus::interrupt::Critical::enter();
    let outcome = zfocus::servo::servo(stage, &mut camera, &mut classifier, &options)
        .map_err(anyhow::Error::from);
    camera.stop();
    let outcome = crate::cli::common::stopping(stage, outcome)?;
    let backend = classifier.backend().describe();
    super::print_outcome(
        c,
        rig,
        &backend,
        options.roi_peak_offset_um,
        false,
        &outcome,
    );
    Ok(outcome.converged)
}
