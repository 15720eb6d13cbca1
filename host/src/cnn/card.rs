//! The model card's machine-readable half: the `.json` beside each `.onnx` in `models/`
//! (`models/README.md` describes it), telling the host how to prepare a frame for the
//! network and what each output's classes mean.

use std::path::Path;

use serde::Deserialize;

use super::CnnError;
use crate::fit::{ModelKind, ModelSpec};

/// What one classifier head estimates.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Quantity {
    /// Defocus (depth) class, um.
    DepthUm,
    /// Out-of-plane pitch, degrees.
    PitchDeg,
    /// Out-of-plane roll, degrees.
    RollDeg,
    /// Planar rotation, degrees.
    YawDeg,
}

impl Quantity {
    /// The JSON name (`depth_um`, ...).
    pub fn name(self) -> &'static str {
        match self {
            Quantity::DepthUm => "depth_um",
            Quantity::PitchDeg => "pitch_deg",
            Quantity::RollDeg => "roll_deg",
            Quantity::YawDeg => "yaw_deg",
        }
    }
}

/// How the network's input is made from a gray frame (paper 1 eq. 12; paper 2's full
/// frame, downsampled).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InputSpec {
    /// The input tensor's name in the ONNX graph.
    pub name: String,
    /// Channels (1: gray).
    pub channels: usize,
    /// Input height, pixels (= crop height / block).
    pub height: usize,
    /// Input width, pixels (= crop width / block).
    pub width: usize,
    /// The size of the frames the network was trained on, [height, width] pixels; a
    /// frame of another size is refused ([`crate::fit`]). Cards from before issue 17
    /// lack it, and then only the crop must fit.
    #[serde(default)]
    pub frame: Option<[usize; 2]>,
    /// The central crop of the frame, [height, width] pixels.
    pub crop: [usize; 2],
    /// Side of the non-overlapping blocks averaged into one input pixel.
    pub block: usize,
    /// `eq12`: subtract the image's mean, divide by 128 (paper 1 eq. 12).
    pub normalise: String,
}

/// One classifier output.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HeadSpec {
    /// The output tensor's name in the ONNX graph; its values are logits.
    pub output: String,
    /// What the classes are classes of.
    pub quantity: Quantity,
    /// The class centres, in logit order, in the quantity's unit.
    pub centres: Vec<f64>,
    /// The width of a class, same unit.
    pub width: f64,
    /// For angles that wrap: the period (90 or 360 degrees); `null` otherwise.
    pub circular: Option<f64>,
}

/// The metadata of one ONNX classifier.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct ModelCard {
    /// Model name.
    pub name: String,
    /// The simulated scene it was trained on (`pipette`, `robot-a`, ...).
    pub scene: String,
    /// Input preparation.
    pub input: InputSpec,
    /// The outputs.
    pub heads: Vec<HeadSpec>,
}

/// Why a model card was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum CardError {
    /// Not a card: the JSON does not parse into one (serde's message).
    #[error("{0}")]
    Json(String),
    /// A card whose parts disagree (e.g. a crop larger than the frame).
    #[error("{0}")]
    Invalid(String),
}

impl ModelCard {
    /// Reads and checks the card `path` (the model's `.json`).
    pub fn read(path: &Path) -> Result<ModelCard, CnnError> {
        let bad = |reason: String| CnnError::Card {
            path: path.to_owned(),
            reason,
        };
        let text = crate::infile::read_text(path)
            .map_err(|e| bad(format!("cannot read it ({e}); every model needs its card beside it, with the same name and .json")))?;
        ModelCard::parse(&text).map_err(|e| bad(e.to_string()))
    }

    /// Parses and checks a card's text; the reason if it does not parse or fit.
    pub fn parse(text: &str) -> Result<ModelCard, CardError> {
        let card: ModelCard =
            serde_json::from_str(text).map_err(|e| CardError::Json(e.to_string()))?;
        card.check()?;
        Ok(card)
    }

    /// The card beside `model` (same stem, `.json`).
    pub fn beside(model: &Path) -> Result<ModelCard, CnnError> {
        ModelCard::read(&model.with_extension("json"))
    }

    /// Consistency of the numbers; the reason if they do not fit.
    pub fn check(&self) -> Result<(), CardError> {
        self.inconsistency().map_err(CardError::Invalid)
    }

    /// What [`ModelCard::check`] refuses, in words.
    fn inconsistency(&self) -> Result<(), String> {
        let i = &self.input;
        if i.channels != 1 {
            return Err(format!(
                "input.channels {}: only gray (1) frames are supported",
                i.channels
            ));
        }
        if i.block == 0 || i.height == 0 || i.width == 0 {
            return Err("input.block, height and width must be above 0".into());
        }
        if i.crop != [i.height * i.block, i.width * i.block] {
            return Err(format!(
                "input.crop {:?} is not [height x block, width x block] = [{}, {}]",
                i.crop,
                i.height * i.block,
                i.width * i.block
            ));
        }
        if let Some(frame) = i.frame {
            if frame[0] < i.crop[0] || frame[1] < i.crop[1] {
                return Err(format!(
                    "input.frame {frame:?} is smaller than input.crop {:?}",
                    i.crop
                ));
            }
        }
        if i.normalise != "eq12" {
            return Err(format!(
                "input.normalise {:?}: only \"eq12\" is known",
                i.normalise
            ));
        }
        if self.heads.is_empty() {
            return Err("no heads".into());
        }
        for h in &self.heads {
            if h.centres.len() < 2 {
                return Err(format!(
                    "head {:?} has {} classes; at least 2",
                    h.output,
                    h.centres.len()
                ));
            }
            if !(h.centres.iter().all(|c| c.is_finite()) && h.width.is_finite() && h.width > 0.0) {
                return Err(format!(
                    "head {:?}: centres and width must be finite, width > 0",
                    h.output
                ));
            }
            if let Some(p) = h.circular {
                if !(p.is_finite() && p > 0.0) {
                    return Err(format!(
                        "head {:?}: circular period {p} must be > 0",
                        h.output
                    ));
                }
            }
        }
        Ok(())
    }

    /// A depth classifier (one depth head and nothing else) or a pose model (pose
    /// heads beside or without a depth level).
    pub fn kind(&self) -> ModelKind {
        if self.heads.iter().all(|h| h.quantity == Quantity::DepthUm) {
            ModelKind::DepthClassifier
        } else {
            ModelKind::PoseModel
        }
    }

    /// What the network was made for, named `name` in messages ([`crate::fit`]).
    pub fn spec(&self, name: impl Into<String>) -> ModelSpec {
        ModelSpec {
            name: name.into(),
            kind: self.kind(),
            scene: Some(self.scene.clone()),
            // Cards keep [height, width] like the crop; fit keeps [width, height].
            frame_px: self.input.frame.map(|[h, w]| {
                [
                    u32::try_from(w).unwrap_or(u32::MAX),
                    u32::try_from(h).unwrap_or(u32::MAX),
                ]
            }),
        }
    }

    /// The head estimating `q`, if any.
    pub fn head(&self, q: Quantity) -> Option<(usize, &HeadSpec)> {
        self.heads.iter().enumerate().find(|(_, h)| h.quantity == q)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const PIPETTE: &str = r#"{
      "name": "pipette-depth", "scene": "pipette",
      "input": {"name": "input", "channels": 1, "height": 100, "width": 100,
                "frame": [800, 800], "crop": [800, 800], "block": 8, "normalise": "eq12"},
      "heads": [{"output": "depth", "quantity": "depth_um",
                 "centres": [-120, -90, -60, -30, 0, 30, 60, 90, 120], "width": 30.0, "circular": null}]
    }"#;

    #[test]
    fn a_card_parses_and_checks() {
        let c: ModelCard = serde_json::from_str(PIPETTE).unwrap();
        c.check().unwrap();
        assert_eq!(c.heads[0].centres.len(), 9);
        assert_eq!(c.head(Quantity::DepthUm).unwrap().0, 0);
        assert!(c.head(Quantity::YawDeg).is_none());
        assert_eq!(c.kind(), ModelKind::DepthClassifier);
        let spec = c.spec("p");
        assert_eq!(spec.frame_px, Some([800, 800]));
        assert_eq!(spec.scene.as_deref(), Some("pipette"));
    }

    #[test]
    fn a_card_with_pose_heads_is_a_pose_model_and_old_cards_have_no_frame() {
        let pose = PIPETTE.replace(
            r#"{"output": "depth""#,
            r#"{"output": "yaw", "quantity": "yaw_deg", "centres": [0, 45], "width": 45.0, "circular": 90},
               {"output": "depth""#,
        );
        let c = ModelCard::parse(&pose).unwrap();
        assert_eq!(c.kind(), ModelKind::PoseModel);
        let old = ModelCard::parse(&PIPETTE.replace(r#""frame": [800, 800], "#, "")).unwrap();
        assert_eq!(old.spec("p").frame_px, None);
        let small = PIPETTE.replace("[800, 800], \"crop", "[640, 800], \"crop");
        assert!(ModelCard::parse(&small)
            .unwrap_err()
            .to_string()
            .contains("smaller than input.crop"));
    }

    #[test]
    fn inconsistent_cards_are_refused_with_the_reason() {
        let bad_crop = PIPETTE.replace("[800, 800]", "[800, 640]");
        let c: ModelCard = serde_json::from_str(&bad_crop).unwrap();
        assert!(c.check().unwrap_err().to_string().contains("crop"));
        let bad_norm = PIPETTE.replace("eq12", "zscore");
        let c: ModelCard = serde_json::from_str(&bad_norm).unwrap();
        assert!(c.check().unwrap_err().to_string().contains("normalise"));
        let one_class = PIPETTE.replace("[-120, -90, -60, -30, 0, 30, 60, 90, 120]", "[0]");
        let c: ModelCard = serde_json::from_str(&one_class).unwrap();
        assert!(c.check().unwrap_err().to_string().contains("at least 2"));
        assert!(serde_json::from_str::<ModelCard>(&PIPETTE.replace("depth_um", "speed")).is_err());
    }
}
