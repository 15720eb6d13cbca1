//! `zfocus serve --port PATH --camera gige[:ID] --model FILE`: the service on a
//! controller behind a serial port with a live GenICam camera (the `genicam` build).
//! The frame loop is the simulated rig's ([`zfocus::serve::FrameLoop`]); what differs is
//! where the stage and the frames come from, and that the camera's clock is put on the
//! controller's before the first frame (and kept there by the loop).

use std::sync::Arc;

use super::{Jobs, ServeArgs};
use zfocus::serve::Shared;

/// The frame loop's thread on a real rig: opens the port and the camera, maps the
/// camera's clock onto the controller's, reports ready (or why not), then runs until
/// the service ends; its last line for the log.
#[cfg(feature = "genicam")]
pub(super) fn rig_thread(
    a: &ServeArgs,
    model: zfocus::depth::DepthModel,
    jobs: Jobs,
    ready: std::sync::mpsc::Sender<Result<(), String>>,
    shared: std::sync::mpsc::Receiver<Arc<Shared>>,
) -> String {
    use anyhow::Context as _;
    use zfocus::camera::genicam::GenicamCamera;
    use zfocus::serve::{FrameLoop, LoopConfig};

    let built = (|| -> anyhow::Result<_> {
        let port = a.rig.port.as_deref().unwrap_or_default();
        let id = crate::cli::common::genicam::gige_id(a.rig.camera.as_deref().unwrap_or("gige"))?;
        let settings = crate::cli::common::genicam::settings(
            &a.rig.genicam,
            a.rig.genicam.frame_rate(a.fps()),
        )?;
        let mut stage =
            zfocus::SerialStage::open(port).with_context(|| format!("cannot open {port}"))?;
        let mut camera = GenicamCamera::open(id.as_deref(), &settings)?;
        crate::cli::common::genicam::check_bit_depth(&camera, model.frame_bit_depth(), false)?;
        camera
            .sync_controller(&mut stage, 32)
            .context("cannot put the camera's clock on the controller's")?;
        FrameLoop::new(
            stage,
            camera,
            super::estimator_config(),
            model,
            LoopConfig {
                fps: a.fps(),
                estimator: zfocus::hybrid::Estimator::Gpr,
                focuser: zfocus::autofocus::FocuserConfig::default(),
            },
        )
        .map_err(|e| anyhow::anyhow!("{}", e.error))
    })();
    super::start(
        built.map(|l| move |shared: &Shared, jobs| l.run(shared, jobs)),
        jobs,
        &ready,
        &shared,
    )
}

/// Without live-camera support: validation refuses `--port` first, so this only says so.
#[cfg(not(feature = "genicam"))]
pub(super) fn rig_thread(
    _: &ServeArgs,
    _: zfocus::depth::DepthModel,
    _: Jobs,
    ready: std::sync::mpsc::Sender<Result<(), String>>,
    _: std::sync::mpsc::Receiver<Arc<Shared>>,
) -> String {
    let _ = ready.send(Err(crate::cli::common::genicam::NOT_BUILT.into()));
    "the frame loop did not start".into()
}
