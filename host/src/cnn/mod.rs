//! CNN classifiers (paper 2's pipette depth classes, paper 1's microrobot pose and
//! depth levels): ONNX models from `models/`, run with `ort` on tract or ONNX Runtime.
//!
//! A model is a `.onnx` file with its card beside it (same stem, `.json`,
//! [`card::ModelCard`]): the card says how a frame becomes the input tensor
//! ([`preprocess`]) and what the classes of each output are. [`Classifier::load`]
//! checks the graph against the card (input name and shape, one `[N, K]` output per
//! head with K classes) before anything runs, so a wrong file fails at load with the
//! reason, not at the first frame.

pub mod backend;
pub mod card;
pub mod preprocess;
pub mod shipped;

use std::f64::consts::TAU;
use std::path::{Path, PathBuf};

use ort::session::builder::GraphOptimizationLevel;
use ort::session::Session;
use ort::value::{TensorElementType, TensorRef, ValueType};
use serde::Serialize;

use crate::frames::Frame;
pub use backend::{Backend, BackendChoice};
pub use card::{CardError, HeadSpec, InputSpec, ModelCard, Quantity};
pub use shipped::{ModelSource, Shipped};

/// Why a classifier cannot load or run.
#[derive(Debug, thiserror::Error)]
pub enum CnnError {
    /// The inference engine cannot be set up.
    #[error("backend: {0}")]
    Backend(String),
    /// The model card (`.json`) is missing or inconsistent.
    #[error("model card {}: {reason}", path.display())]
    Card {
        /// The card.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// The file is not an ONNX model the engine can load.
    #[error("{}: not a loadable ONNX model: {reason}", path.display())]
    NotOnnx {
        /// The model file.
        path: PathBuf,
        /// The engine's message.
        reason: String,
    },
    /// The graph does not match its card.
    #[error("{}: the graph does not match its card: {reason}", path.display())]
    Mismatch {
        /// The model file.
        path: PathBuf,
        /// What differs.
        reason: String,
    },
    /// A frame is smaller than the model's crop.
    #[error("the frame is {} x {} px but the model crops {} x {} px from it (height x width)", frame[0], frame[1], crop[0], crop[1])]
    FrameTooSmall {
        /// Frame height, width.
        frame: [usize; 2],
        /// Crop height, width.
        crop: [usize; 2],
    },
    /// The engine failed while running.
    #[error("inference failed: {0}")]
    Run(String),
}

/// One head's answer for one frame.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct HeadResult {
    /// The quantity (`depth_um`, `pitch_deg`, ...).
    pub quantity: &'static str,
    /// The most probable class, from 0.
    pub class: usize,
    /// That class's centre, in the quantity's unit.
    pub centre: f64,
    /// The probability-weighted mean of the class centres (circular for wrapping angles).
    pub mean: f64,
    /// The probability-weighted standard deviation about `mean`, same unit (the
    /// circular standard deviation for wrapping angles).
    pub spread: f64,
    /// The most probable class's probability.
    pub confidence: f64,
    /// Softmax of the logits, in class order.
    pub probabilities: Vec<f64>,
}

/// Every head's answer for one frame.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Classification {
    /// In the card's head order.
    pub heads: Vec<HeadResult>,
}

impl Classification {
    /// The answer of the head estimating `q`.
    pub fn get(&self, q: Quantity) -> Option<&HeadResult> {
        self.heads.iter().find(|h| h.quantity == q.name())
    }
}

/// A loaded ONNX classifier with its card.
pub struct Classifier {
    session: Session,
    card: ModelCard,
    backend: &'static Backend,
    path: PathBuf,
    /// Input scratch, reused between calls.
    input: Vec<f32>,
}

impl std::fmt::Debug for Classifier {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Classifier")
            .field("path", &self.path)
            .field("card", &self.card.name)
            .field("backend", &self.backend.name())
            .finish()
    }
}

impl Classifier {
    /// Loads `model` (and the card beside it) on the engine `choice` asks for. Runs on
    /// one intra-op thread: batch-1 latency on this class of machine is best that way,
    /// and callers parallelise across frames if they want to.
    pub fn load(model: &Path, choice: BackendChoice) -> Result<Classifier, CnnError> {
        // The model first: a missing model is named as such, not as its missing card.
        if !model.is_file() {
            return Err(CnnError::NotOnnx {
                path: model.to_owned(),
                reason: "no such file".into(),
            });
        }
        let card = ModelCard::beside(model)?;
        Classifier::build(model, card, choice, |b| b.commit_from_file(model))
    }

    /// Loads a model compiled into the binary ([`shipped`]).
    pub fn load_shipped(
        model: &'static shipped::Shipped,
        choice: BackendChoice,
    ) -> Result<Classifier, CnnError> {
        let path = Path::new(model.path);
        let card = ModelCard::parse(model.card).map_err(|e| CnnError::Card {
            path: path.with_extension("json"),
            reason: e.to_string(),
        })?;
        Classifier::build(path, card, choice, |b| b.commit_from_memory(model.onnx))
    }

    /// Loads the model `source` names.
    pub fn load_from(
        source: &shipped::ModelSource,
        choice: BackendChoice,
    ) -> Result<Classifier, CnnError> {
        match source {
            shipped::ModelSource::Shipped(m) => Classifier::load_shipped(m, choice),
            shipped::ModelSource::File(p) => Classifier::load(p, choice),
        }
    }

    fn build(
        model: &Path,
        card: ModelCard,
        choice: BackendChoice,
        commit: impl FnOnce(&mut ort::session::builder::SessionBuilder) -> ort::Result<Session>,
    ) -> Result<Classifier, CnnError> {
        let (backend, env) = backend::init(choice)?;
        let not_onnx = |e: String| CnnError::NotOnnx {
            path: model.to_owned(),
            reason: e,
        };
        let mut builder = Session::builder(env)
            .map_err(|e| not_onnx(e.to_string()))?
            .with_optimization_level(GraphOptimizationLevel::Level3)
            .map_err(|e| not_onnx(e.to_string()))?
            .with_intra_threads(1)
            .map_err(|e| not_onnx(e.to_string()))?;
        let session = commit(&mut builder).map_err(|e| not_onnx(e.to_string()))?;
        check_graph(&session, &card).map_err(|reason| CnnError::Mismatch {
            path: model.to_owned(),
            reason,
        })?;
        Ok(Classifier {
            session,
            card,
            backend,
            path: model.to_owned(),
            input: Vec::new(),
        })
    }

    /// The model's card.
    pub fn card(&self) -> &ModelCard {
        &self.card
    }

    /// The engine running it.
    pub fn backend(&self) -> &'static Backend {
        self.backend
    }

    /// The model file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The input tensor of `frames`, `[N, 1, H, W]` row-major, as the card says.
    pub fn preprocess(&self, frames: &[Frame]) -> Result<Vec<f32>, CnnError> {
        let spec = &self.card.input;
        let per = spec.height * spec.width;
        let mut out = vec![0.0f32; per * frames.len()];
        for (f, chunk) in frames.iter().zip(out.chunks_exact_mut(per)) {
            preprocess::preprocess_into(f, spec, chunk)?;
        }
        Ok(out)
    }

    /// Raw logits of every head for an already prepared input of `n` frames.
    pub fn logits(&mut self, input: &[f32], n: usize) -> Result<Vec<Vec<f32>>, CnnError> {
        let spec = &self.card.input;
        let shape = [n, spec.channels, spec.height, spec.width];
        if input.len() != shape.iter().product::<usize>() || n == 0 {
            return Err(CnnError::Run(format!(
                "input of {} values for {n} frames of {}x{}",
                input.len(),
                spec.height,
                spec.width
            )));
        }
        let tensor =
            TensorRef::from_array_view((shape, input)).map_err(|e| CnnError::Run(e.to_string()))?;
        let outputs = self
            .session
            .run(ort::inputs![spec.name.as_str() => tensor])
            .map_err(|e| CnnError::Run(e.to_string()))?;
        let mut heads = Vec::with_capacity(self.card.heads.len());
        for h in &self.card.heads {
            let value = outputs
                .get(&h.output)
                .ok_or_else(|| CnnError::Run(format!("no output {:?}", h.output)))?;
            let (shape, data) = value
                .try_extract_tensor::<f32>()
                .map_err(|e| CnnError::Run(e.to_string()))?;
            let k = h.centres.len();
            if data.len() != n * k {
                return Err(CnnError::Run(format!(
                    "output {:?} has shape {:?}, not [{n}, {k}]",
                    h.output, &**shape
                )));
            }
            heads.push(data.to_vec());
        }
        Ok(heads)
    }

    /// Classifies a batch of frames (one run of the network).
    pub fn classify_batch(&mut self, frames: &[Frame]) -> Result<Vec<Classification>, CnnError> {
        if frames.is_empty() {
            return Ok(Vec::new());
        }
        let mut input = std::mem::take(&mut self.input);
        input.clear();
        let spec = &self.card.input;
        let per = spec.height * spec.width;
        input.resize(per * frames.len(), 0.0);
        for (f, chunk) in frames.iter().zip(input.chunks_exact_mut(per)) {
            if let Err(e) = preprocess::preprocess_into(f, spec, chunk) {
                self.input = input;
                return Err(e);
            }
        }
        let logits = self.logits(&input, frames.len());
        self.input = input;
        let logits = logits?;
        Ok((0..frames.len())
            .map(|i| Classification {
                heads: self
                    .card
                    .heads
                    .iter()
                    .zip(&logits)
                    .map(|(h, l)| {
                        let k = h.centres.len();
                        interpret(h, &l[i * k..(i + 1) * k])
                    })
                    .collect(),
            })
            .collect())
    }

    /// Classifies one frame.
    pub fn classify(&mut self, frame: &Frame) -> Result<Classification, CnnError> {
        let mut v = self.classify_batch(std::slice::from_ref(frame))?;
        v.pop()
            .ok_or_else(|| CnnError::Run("no result for the frame".into()))
    }
}

/// The graph's one input and the heads' outputs against the card.
fn check_graph(session: &Session, card: &ModelCard) -> Result<(), String> {
    let spec = &card.input;
    let inputs = session.inputs();
    if inputs.len() != 1 {
        return Err(format!("{} inputs; a classifier has one", inputs.len()));
    }
    let input = &inputs[0];
    if input.name() != spec.name {
        return Err(format!(
            "its input is named {:?}, the card says {:?}",
            input.name(),
            spec.name
        ));
    }
    let want = [spec.channels as i64, spec.height as i64, spec.width as i64];
    match input.dtype() {
        ValueType::Tensor { ty, shape, .. } => {
            if *ty != TensorElementType::Float32 {
                return Err(format!("input {:?} is {ty:?}, not f32", spec.name));
            }
            let dims: &[i64] = shape;
            let fits = dims.len() == 4 && dims[1..].iter().zip(want).all(|(&d, w)| d == w || d < 0);
            if !fits {
                return Err(format!(
                    "input {:?} has shape {dims:?}; the card says [N, {}, {}, {}]",
                    spec.name, want[0], want[1], want[2]
                ));
            }
        }
        other => return Err(format!("input {:?} is not a tensor ({other:?})", spec.name)),
    }
    let outputs = session.outputs();
    for h in &card.heads {
        let Some(o) = outputs.iter().find(|o| o.name() == h.output) else {
            let names: Vec<&str> = outputs.iter().map(|o| o.name()).collect();
            return Err(format!(
                "no output {:?} (it has {})",
                h.output,
                names.join(", ")
            ));
        };
        if let ValueType::Tensor { ty, shape, .. } = o.dtype() {
            let dims: &[i64] = shape;
            let k = h.centres.len() as i64;
            if *ty != TensorElementType::Float32 {
                return Err(format!("output {:?} is {ty:?}, not f32", h.output));
            }
            if dims.len() != 2 || (dims[1] >= 0 && dims[1] != k) {
                return Err(format!(
                    "output {:?} has shape {dims:?}; the card lists {k} classes, so [N, {k}]",
                    h.output
                ));
            }
        } else {
            return Err(format!("output {:?} is not a tensor", h.output));
        }
    }
    Ok(())
}

/// Softmax, argmax, and the probability-weighted mean and spread of one head.
pub fn interpret(head: &HeadSpec, logits: &[f32]) -> HeadResult {
    let max = logits.iter().fold(f32::NEG_INFINITY, |a, &b| a.max(b));
    let mut p: Vec<f64> = logits.iter().map(|&l| f64::from(l - max).exp()).collect();
    let total: f64 = p.iter().sum();
    if total.is_finite() && total > 0.0 {
        for v in &mut p {
            *v /= total;
        }
    } else {
        // Non-finite logits: no class is supported; spread the mass evenly.
        let u = 1.0 / p.len() as f64;
        p.iter_mut().for_each(|v| *v = u);
    }
    let (class, confidence) =
        p.iter()
            .copied()
            .enumerate()
            .fold(
                (0, f64::NEG_INFINITY),
                |a, (i, v)| if v > a.1 { (i, v) } else { a },
            );
    let c = &head.centres;
    let (mean, spread) = match head.circular {
        None => {
            let mean: f64 = p.iter().zip(c).map(|(p, c)| p * c).sum();
            let var: f64 = p.iter().zip(c).map(|(p, c)| p * (c - mean).powi(2)).sum();
            (mean, var.max(0.0).sqrt())
        }
        Some(period) => {
            let k = TAU / period;
            let (s, co) = p.iter().zip(c).fold((0.0, 0.0), |(s, co), (p, c)| {
                (s + p * (k * c).sin(), co + p * (k * c).cos())
            });
            let mean = (s.atan2(co) / k).rem_euclid(period);
            let r = s.hypot(co).clamp(1e-12, 1.0);
            (mean, (-2.0 * r.ln()).sqrt() / k)
        }
    };
    HeadResult {
        quantity: head.quantity.name(),
        class,
        centre: c[class],
        mean,
        spread,
        confidence,
        probabilities: p,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn head(centres: Vec<f64>, circular: Option<f64>) -> HeadSpec {
        HeadSpec {
            output: "x".into(),
            quantity: Quantity::DepthUm,
            centres,
            width: 30.0,
            circular,
        }
    }

    #[test]
    fn softmax_argmax_and_weighted_mean() {
        let h = head(vec![-30.0, 0.0, 30.0], None);
        // Logits ln(1), ln(2), ln(1): probabilities 0.25, 0.5, 0.25.
        let r = interpret(&h, &[0.0, 2f32.ln(), 0.0]);
        assert_eq!(r.class, 1);
        assert_eq!(r.centre, 0.0);
        assert!((r.confidence - 0.5).abs() < 1e-7);
        assert!(r.mean.abs() < 1e-6);
        // sqrt(0.25 * 900 * 2) = 21.21
        assert!((r.spread - (450.0f64).sqrt()).abs() < 1e-4, "{r:?}");
        let r = interpret(&h, &[0.0, 0.0, 3f32.ln()]);
        assert!((r.mean - (0.2 * -30.0 + 0.6 * 30.0)).abs() < 1e-5, "{r:?}");
    }

    #[test]
    fn circular_heads_wrap() {
        // Classes 0, 30, 60 of a 90-degree period: equal mass on 0 and 60 averages
        // across the wrap to 75 (= -15), not to 30.
        let h = head(vec![0.0, 30.0, 60.0], Some(90.0));
        let r = interpret(&h, &[0.0, f32::NEG_INFINITY, 0.0]);
        assert!((r.mean - 75.0).abs() < 1e-6, "{r:?}");
        assert!(r.spread > 0.0 && r.spread < 30.0, "{r:?}");
    }

    #[test]
    fn non_finite_logits_give_no_confident_class() {
        let h = head(vec![-30.0, 0.0, 30.0], None);
        let r = interpret(&h, &[f32::NAN, 0.0, 0.0]);
        assert!(r.probabilities.iter().all(|p| p.is_finite()));
        assert!(r.confidence <= 0.5 + 1e-9, "{r:?}");
    }
}
