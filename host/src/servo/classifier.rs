//! The depth classifier the servo reads ([`DepthClassifier`]: the CNN, or a test double)
//! and the check that it suits the camera before anything moves.

use serde::Serialize;

use crate::camera::Camera;
use crate::cnn::{Classifier, Quantity};
use crate::fit::{FrameSpec, ModelKind};
use crate::frames::Frame;

use super::ServoError;

/// The classifier as the servo sees it: one frame in, the tip's depth class out.
pub trait DepthClassifier {
    /// The depth estimate of the tip in `frame`.
    fn depth(&mut self, frame: &Frame) -> Result<DepthClass, ServoError>;

    /// Checks that the classifier suits `frames` (a depth classifier of their scene and
    /// size, [`crate::fit`]); classifiers that cannot say pass.
    fn check_fits(&self, _frames: &FrameSpec<'_>) -> Result<(), ServoError> {
        Ok(())
    }
}

/// Checks `classifier` against the frames `camera` will deliver, before anything moves:
/// [`servo`] and [`bench`] call it first, and a caller that moves before them (the
/// region-offset sweep) calls it itself. Passes a camera that cannot say.
pub fn check_classifier<C, K>(camera: &C, classifier: &K) -> Result<(), ServoError>
where
    C: Camera + ?Sized,
    K: DepthClassifier + ?Sized,
{
    match camera.frame_spec() {
        Some(frames) => classifier.check_fits(&frames),
        None => Ok(()),
    }
}

/// A depth class read from one frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct DepthClass {
    /// The most probable class's centre, um.
    pub centre_um: f64,
    /// The probability-weighted mean of the class centres, um.
    pub mean_um: f64,
    /// The probability of the most probable class.
    pub confidence: f64,
    /// Whether the most probable class is the central one (the one holding 0 um).
    pub central: bool,
    /// The classes' width, um.
    pub width_um: f64,
}

impl DepthClassifier for Classifier {
    fn check_fits(&self, frames: &FrameSpec<'_>) -> Result<(), ServoError> {
        let spec = self.card().spec(self.path().display().to_string());
        Ok(crate::fit::check(
            &spec,
            frames,
            Some(ModelKind::DepthClassifier),
        )?)
    }

    fn depth(&mut self, frame: &Frame) -> Result<DepthClass, ServoError> {
        let c = self.classify(frame)?;
        let head = c
            .get(Quantity::DepthUm)
            .ok_or_else(|| ServoError::NoDepthHead(self.path().display().to_string()))?;
        let width = self
            .card()
            .heads
            .iter()
            .find(|h| h.quantity == Quantity::DepthUm)
            .map_or(0.0, |h| h.width);
        Ok(DepthClass {
            centre_um: head.centre,
            mean_um: head.mean,
            confidence: head.confidence,
            central: head.centre.abs() <= 0.5 * width,
            width_um: width,
        })
    }
}
