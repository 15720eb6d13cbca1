//! The models the project ships (`models/*.onnx` and their cards), compiled into the
//! binary so that an installed `zfocus` finds them in any directory (issue 17). A
//! `--model FILE` still overrides them; this module only names and hands out bytes.

use std::fmt;
use std::path::{Path, PathBuf};

use super::{CnnError, ModelCard};

/// One model compiled into the binary.
pub struct Shipped {
    /// Its short name (`pipette-depth`).
    pub name: &'static str,
    /// Where it lives in the repository, for messages (`models/pipette-depth.onnx`).
    pub path: &'static str,
    /// The ONNX graph.
    pub onnx: &'static [u8],
    /// The card (`.json`), as text.
    pub card: &'static str,
}

macro_rules! shipped {
    ($name:literal) => {
        Shipped {
            name: $name,
            path: concat!("models/", $name, ".onnx"),
            onnx: include_bytes!(concat!("../../../models/", $name, ".onnx")),
            card: include_str!(concat!("../../../models/", $name, ".json")),
        }
    };
}

/// Paper 2's pipette depth classifier (WLoss): `servo`'s and `demo`'s default.
pub static PIPETTE_DEPTH: Shipped = shipped!("pipette-depth");
/// The same network trained with plain cross-entropy (the ablation).
pub static PIPETTE_DEPTH_CE: Shipped = shipped!("pipette-depth-ce");
/// Paper 1's robot A pose and depth-level model: `track --scene robot-a`'s default.
pub static ROBOT_A: Shipped = shipped!("robot-a");
/// Robot B, by transfer from robot A: `track --scene robot-b`'s default.
pub static ROBOT_B: Shipped = shipped!("robot-b");

/// Every shipped model.
pub static ALL: [&Shipped; 4] = [&PIPETTE_DEPTH, &PIPETTE_DEPTH_CE, &ROBOT_A, &ROBOT_B];

/// The shipped model called `name` (`robot-a`), if there is one.
pub fn by_name(name: &str) -> Option<&'static Shipped> {
    ALL.iter().copied().find(|m| m.name == name)
}

/// Where a classifier comes from: the binary, or a file the user named.
#[derive(Debug, Clone, PartialEq)]
pub enum ModelSource {
    /// Compiled in.
    Shipped(&'static Shipped),
    /// `--model FILE` (its card beside it).
    File(PathBuf),
}

impl fmt::Debug for Shipped {
    // The name, not the megabytes of the graph.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Shipped").field("path", &self.path).finish()
    }
}

impl PartialEq for Shipped {
    fn eq(&self, other: &Self) -> bool {
        self.name == other.name
    }
}

impl ModelSource {
    /// `file` if given, else the shipped `default`.
    pub fn file_or(file: Option<PathBuf>, default: &'static Shipped) -> ModelSource {
        file.map_or(ModelSource::Shipped(default), ModelSource::File)
    }
}

impl ModelSource {
    /// Its card, read and checked: beside the file (a missing model is named as such,
    /// not as its missing card), or compiled in.
    pub fn card(&self) -> Result<ModelCard, CnnError> {
        match self {
            ModelSource::Shipped(m) => ModelCard::parse(m.card).map_err(|e| CnnError::Card {
                path: Path::new(m.path).with_extension("json"),
                reason: e.to_string(),
            }),
            ModelSource::File(p) if !p.is_file() => Err(CnnError::NotOnnx {
                path: p.clone(),
                reason: "no such file".into(),
            }),
            ModelSource::File(p) => ModelCard::beside(p),
        }
    }
}

impl fmt::Display for ModelSource {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ModelSource::Shipped(m) => write!(f, "{} (built in)", m.path),
            ModelSource::File(p) => write!(f, "{}", p.display()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fit::ModelKind;

    #[test]
    fn every_shipped_model_has_a_valid_card_of_its_name() {
        for m in ALL {
            let card = ModelCard::parse(m.card).unwrap_or_else(|e| panic!("{}: {e}", m.name));
            assert_eq!(card.name, m.name);
            // An ONNX file is a protobuf ModelProto; field 1 (ir_version) comes first.
            assert_eq!(m.onnx.first(), Some(&0x08), "{}", m.name);
            assert!(m.onnx.len() > 100_000, "{}: {} bytes", m.name, m.onnx.len());
        }
        assert_eq!(
            ModelCard::parse(PIPETTE_DEPTH.card).unwrap().kind(),
            ModelKind::DepthClassifier
        );
        assert_eq!(
            ModelCard::parse(ROBOT_A.card).unwrap().kind(),
            ModelKind::PoseModel
        );
        assert_eq!(
            by_name("robot-b").map(|m| m.path),
            Some("models/robot-b.onnx")
        );
        assert!(by_name("robot-c").is_none());
    }

    #[test]
    fn a_file_overrides_the_shipped_default() {
        assert_eq!(
            ModelSource::file_or(None, &PIPETTE_DEPTH).to_string(),
            "models/pipette-depth.onnx (built in)"
        );
        let f = ModelSource::file_or(Some("/tmp/m.onnx".into()), &PIPETTE_DEPTH);
        assert_eq!(f, ModelSource::File("/tmp/m.onnx".into()));
        assert_eq!(f.to_string(), "/tmp/m.onnx");
        let e = ModelSource::File("/nonexistent/m.onnx".into())
            .card()
            .unwrap_err();
        assert_eq!(
            e.to_string(),
            "/nonexistent/m.onnx: not a loadable ONNX model: no such file"
        );
        let card = ModelSource::file_or(None, &ROBOT_B).card().unwrap();
        assert_eq!(card.scene, "robot-b");
    }
}
