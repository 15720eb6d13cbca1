//! `zfocus classify`: run an ONNX classifier from `models/` over image files.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context as _;
use clap::Args;
use serde::Serialize;
use zfocus::cnn::{BackendChoice, Classification, Classifier};
use zfocus::fit::FrameSpec;
use zfocus::frames::{Frame, FrameSource as _, ImageFolder};

use crate::cli::common::print_error;

/// `long_about` of `zfocus classify`.
pub const CLASSIFY_ABOUT: &str = "\
Classify frames with a CNN from models/ (ONNX, run with ort): paper 2's pipette depth
classes, paper 1's microrobot pose (pitch, roll), depth level and planar rotation.

Each model needs its card beside it (same name, .json): how a frame becomes the
network's input (a central crop, block-averaged, paper 1 eq. 12's normalisation) and the
classes of each output. The graph is checked against the card when it loads.

For every frame and head it prints the most probable class, its centre, the
probability-weighted mean of the class centres (a continuous estimate), the spread
about it, and the top probability; --json adds every class's probability.

Backends (--backend): tract (pure Rust, always available) or onnxruntime (ONNX Runtime
1.31, in builds with `--features onnxruntime`, loaded from $ORT_DYLIB_PATH or
target/onnxruntime/ as scripts/fetch-onnxruntime.sh leaves it). auto, the default, takes
onnxruntime when it is there, else tract. The choice is printed.

FILE: PNG or TIFF images (multi-page TIFFs give one frame per page) or folders of them;
16-bit frames are scaled to 8-bit values first.

Example:
  zfocus sim frame --scene pipette --defocus-um 60 --out tip.png
  zfocus classify --model models/pipette-depth.onnx tip.png";

/// `zfocus classify`: the command line.
#[derive(Debug, Clone, Args)]
pub struct ClassifyArgs {
    /// The ONNX model (its card, the same name with .json, must sit beside it).
    #[arg(long, value_name = "ONNX")]
    pub model: PathBuf,
    /// Images or folders of images.
    #[arg(value_name = "FILE", required = true)]
    pub files: Vec<PathBuf>,
    /// Inference engine.
    #[arg(long, value_enum, default_value = "auto")]
    pub backend: BackendChoice,
    /// Frames per network run (1: lowest latency; more: higher throughput).
    #[arg(long, default_value_t = 1, value_name = "N")]
    pub batch: usize,
    /// Print one JSON object.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Serialize)]
struct Row {
    file: String,
    index: usize,
    #[serde(flatten)]
    result: Classification,
}

/// Runs `zfocus classify`; returns the exit code.
pub fn main_classify(args: ClassifyArgs, usage: u8) -> ExitCode {
    if args.batch == 0 || args.batch > 1024 {
        print_error(
            &format!("--batch {} must be 1..=1024", args.batch),
            args.json,
        );
        return ExitCode::from(usage);
    }
    match run(&args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            print_error(&format!("{e:#}"), args.json);
            ExitCode::FAILURE
        }
    }
}

/// A FILE as frames, each with the name to print.
fn frames_of(path: &Path) -> anyhow::Result<Vec<(String, Frame)>> {
    let mut out = Vec::new();
    // A fifo or a device is refused before it is opened.
    if zfocus::infile::file_or_folder(path)? {
        let mut source = ImageFolder::open(path)?;
        let files: Vec<String> = source
            .files()
            .iter()
            .map(|f| f.display().to_string())
            .collect();
        let single_pages = files.len();
        // Within the memory budget, or refused before it is exceeded.
        let frames = source.read_all()?;
        let by_file = frames.len() == single_pages;
        for f in frames {
            let name = if by_file {
                files[f.index].clone()
            } else {
                path.display().to_string()
            };
            out.push((name, f));
        }
    } else {
        let mut source = ImageFolder::from_files(vec![path.to_owned()])?;
        for f in source.read_all()? {
            out.push((path.display().to_string(), f));
        }
    }
    Ok(out)
}

fn run(a: &ClassifyArgs) -> anyhow::Result<()> {
    let mut classifier = Classifier::load(&a.model, a.backend)?;
    let backend = classifier.backend().describe();
    if !a.json {
        eprintln!("backend: {backend}");
    }
    let spec = classifier.card().spec(a.model.display().to_string());
    let mut rows = Vec::new();
    for path in &a.files {
        let frames = frames_of(path).with_context(|| format!("cannot read {}", path.display()))?;
        // Every frame against the card before any is classified: a network run on frames
        // it was not trained for prints confident nonsense (robot-a on a pipette frame).
        for (name, f) in &frames {
            let size = FrameSpec {
                size_px: [f.width_px, f.height_px],
                scene: None,
            };
            zfocus::fit::check(&spec, &size, None).with_context(|| {
                format!("--model {} on {name}, frame {}", a.model.display(), f.index)
            })?;
        }
        for chunk in frames.chunks(a.batch) {
            let batch: Vec<Frame> = chunk.iter().map(|(_, f)| f.clone()).collect();
            let results = classifier
                .classify_batch(&batch)
                .with_context(|| format!("{}", path.display()))?;
            for ((name, f), r) in chunk.iter().zip(results) {
                rows.push(Row {
                    file: name.clone(),
                    index: f.index,
                    result: r,
                });
            }
        }
    }
    if a.json {
        println!(
            "{}",
            serde_json::json!({
                "model": crate::cli::common::json_path(&a.model),
                "name": classifier.card().name,
                "backend": classifier.backend().name(),
                "backend_detail": backend,
                "frames": rows,
            })
        );
        return Ok(());
    }
    println!(
        "{:<40} {:>5}  {:<10} {:>5} {:>9} {:>9} {:>8} {:>6}",
        "file", "index", "quantity", "class", "centre", "mean", "spread", "p"
    );
    for r in &rows {
        for h in &r.result.heads {
            println!(
                "{:<40} {:>5}  {:<10} {:>5} {:>9.2} {:>9.2} {:>8.2} {:>6.3}",
                r.file, r.index, h.quantity, h.class, h.centre, h.mean, h.spread, h.confidence
            );
        }
    }
    Ok(())
}
