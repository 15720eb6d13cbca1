//! CNN classifier speed, batch 1, one intra-op thread, preprocessing included (issue 6:
//! pipette >= 100 frames/s on tract and >= 300 on ONNX Runtime; robot >= 500 on tract).
//!
//! ```text
//! cargo bench -p zfocus --bench cnn                                   # tract
//! cargo bench -p zfocus --features onnxruntime --bench cnn -- onnxruntime
//! ```
//! One engine per process (ort's rule), so each backend is its own run. Prints, per
//! model: file size, load time, the median and spread of frames/s over 7 rounds, and of
//! the preprocessing alone (us per frame).

use std::path::Path;
use std::time::Instant;

use zfocus::cnn::{BackendChoice, Classifier};
use zfocus::frames::{FrameSource as _, ImageFolder};

fn main() {
    let backend = if std::env::args().any(|a| a == "onnxruntime") {
        BackendChoice::Onnxruntime
    } else {
        BackendChoice::Tract
    };
    let models = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models");
    let cases = [
        ("pipette-depth", "pipette-c06_0000.png", 100),
        ("robot-a", "robot-a-c05_0000.png", 500),
        ("robot-b", "robot-b-c05_0001.png", 500),
    ];
    for (name, png, per_round) in cases {
        let onnx = models.join(format!("{name}.onnx"));
        if !onnx.is_file() {
            println!("{name}: no {} (not trained yet)", onnx.display());
            continue;
        }
        let t = Instant::now();
        let mut c = match Classifier::load(&onnx, backend) {
            Ok(c) => c,
            Err(e) => {
                eprintln!("{name}: {e}");
                std::process::exit(1);
            }
        };
        let load_ms = t.elapsed().as_secs_f64() * 1e3;
        let png = models.join("testdata").join(png);
        let frame =
            match ImageFolder::from_files(vec![png.clone()]).and_then(|mut s| s.next_frame()) {
                Ok(Some(f)) => f,
                _ => {
                    println!("{name}: cannot read {}", png.display());
                    continue;
                }
            };
        for _ in 0..10 {
            c.classify(&frame).expect("classify");
        }
        let mut rates: Vec<f64> = (0..7)
            .map(|_| {
                let t = Instant::now();
                for _ in 0..per_round {
                    std::hint::black_box(c.classify(&frame).expect("classify"));
                }
                per_round as f64 / t.elapsed().as_secs_f64()
            })
            .collect();
        rates.sort_by(f64::total_cmp);
        // The preprocessing alone (issue 23): the crop, block means and eq. (12).
        let frames = [frame.clone()];
        let mut prep_us: Vec<f64> = (0..7)
            .map(|_| {
                let t = Instant::now();
                for _ in 0..per_round {
                    std::hint::black_box(c.preprocess(&frames).expect("preprocess"));
                }
                t.elapsed().as_secs_f64() * 1e6 / per_round as f64
            })
            .collect();
        prep_us.sort_by(f64::total_cmp);
        let size_kb = std::fs::metadata(&onnx).map_or(0, |m| m.len()) / 1024;
        println!(
            "{name:<14} {:<12} {size_kb:>6} KB  load {load_ms:>6.1} ms  {:>7.0} frames/s median (min {:.0}, max {:.0}; 7 rounds of {per_round}, batch 1, 1 thread, incl. preprocessing); preprocessing alone {:.1} us median (min {:.1}, max {:.1})",
            c.backend().name(),
            rates[3],
            rates[0],
            rates[6],
            prep_us[3],
            prep_us[0],
            prep_us[6]
        );
    }
}
