//! `zfocus calibrate --port PATH --camera gige[:ID]`: the calibration sweep on a
//! controller behind a serial port with a live GenICam camera (the `genicam` build).
//! The sweep is about the piezo's present position (where the operator focused), each
//! frame taken after the move settled and labelled with the controller's settled
//! position; the object must be still.

use super::Sweep;
use crate::cli::common::genicam::GenicamArgs;

/// Checks the camera's settings before anything is opened.
pub(super) fn validate(genicam: &GenicamArgs, fps: Option<f64>) -> anyhow::Result<()> {
    #[cfg(feature = "genicam")]
    {
        crate::cli::common::genicam::settings(genicam, fps)?;
        Ok(())
    }
    #[cfg(not(feature = "genicam"))]
    {
        let _ = (genicam, fps);
        anyhow::bail!(crate::cli::common::genicam::NOT_BUILT)
    }
}

#[cfg(not(feature = "genicam"))]
pub(super) fn sweep(
    _: &super::Controller,
    _: Option<&str>,
    _: &GenicamArgs,
    _: Option<f64>,
    _: &[f64],
) -> anyhow::Result<Sweep> {
    anyhow::bail!(crate::cli::common::genicam::NOT_BUILT)
}

/// The sweep: `positions` are offsets from the piezo's present position, um.
#[cfg(feature = "genicam")]
pub(super) fn sweep(
    port: &super::Controller,
    camera: Option<&str>,
    genicam: &GenicamArgs,
    fps: Option<f64>,
    positions: &[f64],
) -> anyhow::Result<Sweep> {
    use anyhow::Context as _;
    use zfocus::calibrate::{sweep, Label, SweepPlan};
    use zfocus::camera::genicam::GenicamCamera;
    use zfocus::Axis;

    let settings = crate::cli::common::genicam::settings(genicam, fps)?;
    let mut stage = port.open()?;
    let status = stage.status()?;
    let piezo = status
        .axis(Axis::Piezo)
        .context("the controller has no piezo axis")?;
    if piezo.moving {
        anyhow::bail!("the piezo is moving ({:.3} um towards {:.3} um): calibrate from rest, focused on the object", piezo.position_um, piezo.target_um);
    }
    let centre_um = piezo.target_um;
    let info = stage.info()?;
    if let Some(limits) = info.axis(Axis::Piezo) {
        let (lo, hi) = (
            centre_um + positions.first().copied().unwrap_or(0.0),
            centre_um + positions.last().copied().unwrap_or(0.0),
        );
        if lo < limits.min_um || hi > limits.max_um {
            anyhow::bail!(
                "the sweep would take the piezo from {lo:.3} to {hi:.3} um, outside its soft limits {:.3}..={:.3} um: focus nearer the middle of its travel, or narrow --z-from-um/--z-to-um",
                limits.min_um,
                limits.max_um
            );
        }
    }
    let mut cam = GenicamCamera::open(camera, &settings)?;
    let plan = SweepPlan {
        axis: Axis::Piezo,
        centre_um,
        offsets_um: positions.to_vec(),
        settle_timeout_s: 5.0,
        label: Label::Settled,
        return_to_centre: true,
    };
    // Ctrl-C, SIGTERM or a failed step stop the piezo this sweep moved (common::stopping).
    let _critical = zfocus::interrupt::Critical::enter();
    let bar = crate::cli::common::progress(positions.len(), "sweep");
    let swept = sweep(stage.as_mut(), &mut cam, &plan, |_| bar.inc(1)).map_err(anyhow::Error::from);
    bar.finish_and_clear();
    cam.stop();
    let swept = crate::cli::common::stopping(stage.as_mut(), swept)?;
    let c = cam.counters();
    Ok(Sweep {
        frames: swept.frames,
        z_um: swept.z_um,
        what: format!(
            "piezo sweep of {port} about {centre_um:.3} um with camera {} ({} frames; stream: {} incomplete dropped, {} never arrived)",
            camera.map_or_else(|| "gige".to_owned(), |id| format!("gige:{id}")),
            positions.len(),
            c.incomplete,
            c.missed
        ),
    })
}
