//! Whether a model suits the frames it is about to read (issue 17): the one check that
//! every command taking a model runs before it reads a frame or moves anything.
//!
//! A model says what it was made for ([`ModelSpec`]: its kind, the scene and the frame
//! size it was calibrated or trained on); a camera or a set of frames says what it
//! delivers ([`FrameSpec`]); [`check`] compares the two and names the first mismatch.
//! The GPR models ([`crate::depth::DepthModel`]) and the CNN cards
//! ([`crate::cnn::ModelCard`]) build their [`ModelSpec`] themselves. This module reads no
//! file and touches no stage.

use std::fmt;

/// What a model estimates, as far as a command that needs one kind cares.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ModelKind {
    /// A GPR depth-from-focus model (`zfocus calibrate`).
    GprDepth,
    /// A CNN whose only head is a depth class (paper 2's pipette classifier).
    DepthClassifier,
    /// A CNN with pose heads (pitch, roll, planar rotation) beside its depth level
    /// (paper 1's microrobot models).
    PoseModel,
}

impl fmt::Display for ModelKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            ModelKind::GprDepth => "GPR depth model",
            ModelKind::DepthClassifier => "depth classifier",
            ModelKind::PoseModel => "pose model",
        })
    }
}

/// What a model was made for.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ModelSpec {
    /// A name for messages (the file, or the card's name).
    pub name: String,
    /// What it estimates.
    pub kind: ModelKind,
    /// The scene it was calibrated or trained on, where recorded.
    pub scene: Option<String>,
    /// The size of the frames (or measured crops) it was calibrated or trained on,
    /// `[width, height]` pixels, where recorded.
    pub frame_px: Option<[u32; 2]>,
}

/// What a camera or a set of frames delivers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameSpec<'a> {
    /// The size the model will see (the frame, or the measured crop of it),
    /// `[width, height]` pixels.
    pub size_px: [u32; 2],
    /// The scene in view, where known (a simulated camera knows it; a file does not).
    pub scene: Option<&'a str>,
}

/// Why a model does not suit the frames.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum Misfit {
    /// Frames (or crops) of another size than the model was calibrated on: focus
    /// measures and a network's input depend on the size.
    #[error("the model was calibrated on {}x{} px frames but these are {}x{} px; crop to the calibrated size or recalibrate", expected[0], expected[1], found[0], found[1])]
    FrameSize {
        /// Calibrated `[width, height]`.
        expected: [u32; 2],
        /// Offered `[width, height]`.
        found: [u32; 2],
    },
    /// Frames of another scene than the model was calibrated on.
    #[error("the model {model} was calibrated on the {expected} scene but these frames are of {found}; use a model of {found} or recalibrate")]
    Scene {
        /// The model's name.
        model: String,
        /// The model's scene.
        expected: String,
        /// The frames' scene.
        found: String,
    },
    /// A model of another kind than the command needs.
    #[error("the model {model} is a {found}, but this needs a {expected}")]
    Kind {
        /// The model's name.
        model: String,
        /// The kind needed.
        expected: ModelKind,
        /// The model's kind.
        found: ModelKind,
    },
}

/// Checks a frame size against the size a model recorded (none recorded: passes).
pub fn check_frame_size(expected: Option<[u32; 2]>, found: [u32; 2]) -> Result<(), Misfit> {
    match expected {
        Some(expected) if expected != found => Err(Misfit::FrameSize { expected, found }),
        _ => Ok(()),
    }
}

/// Checks `model` against `frames`, and its kind against `needs` (any kind: `None`).
/// The frame size is checked first (the message `analyze` has always given), then the
/// scene where both sides know it, then the kind.
pub fn check(
    model: &ModelSpec,
    frames: &FrameSpec<'_>,
    needs: Option<ModelKind>,
) -> Result<(), Misfit> {
    check_frame_size(model.frame_px, frames.size_px)?;
    if let (Some(expected), Some(found)) = (model.scene.as_deref(), frames.scene) {
        if expected != found {
            return Err(Misfit::Scene {
                model: model.name.clone(),
                expected: expected.to_owned(),
                found: found.to_owned(),
            });
        }
    }
    match needs {
        Some(expected) if expected != model.kind => Err(Misfit::Kind {
            model: model.name.clone(),
            expected,
            found: model.kind,
        }),
        _ => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pose_model() -> ModelSpec {
        ModelSpec {
            name: "robot-a".into(),
            kind: ModelKind::PoseModel,
            scene: Some("robot-a".into()),
            frame_px: Some([256, 256]),
        }
    }

    #[test]
    fn a_model_on_its_own_frames_passes() {
        let frames = FrameSpec {
            size_px: [256, 256],
            scene: Some("robot-a"),
        };
        assert_eq!(
            check(&pose_model(), &frames, Some(ModelKind::PoseModel)),
            Ok(())
        );
        assert_eq!(check(&pose_model(), &frames, None), Ok(()));
        // Unknown scene (a file) and no recorded size pass the checks they cannot make.
        let mut m = pose_model();
        m.frame_px = None;
        let anywhere = FrameSpec {
            size_px: [800, 800],
            scene: None,
        };
        assert_eq!(check(&m, &anywhere, None), Ok(()));
    }

    #[test]
    fn each_mismatch_is_named_with_the_numbers() {
        let e = check(
            &pose_model(),
            &FrameSpec {
                size_px: [800, 800],
                scene: Some("pipette"),
            },
            Some(ModelKind::DepthClassifier),
        )
        .unwrap_err();
        // The size comes first, in analyze's words.
        assert_eq!(
            e.to_string(),
            "the model was calibrated on 256x256 px frames but these are 800x800 px; crop to the calibrated size or recalibrate"
        );
        let e = check(
            &pose_model(),
            &FrameSpec {
                size_px: [256, 256],
                scene: Some("robot-b"),
            },
            None,
        )
        .unwrap_err();
        assert_eq!(
            e.to_string(),
            "the model robot-a was calibrated on the robot-a scene but these frames are of robot-b; use a model of robot-b or recalibrate"
        );
        let e = check(
            &pose_model(),
            &FrameSpec {
                size_px: [256, 256],
                scene: Some("robot-a"),
            },
            Some(ModelKind::DepthClassifier),
        )
        .unwrap_err();
        assert_eq!(
            e.to_string(),
            "the model robot-a is a pose model, but this needs a depth classifier"
        );
    }
}
