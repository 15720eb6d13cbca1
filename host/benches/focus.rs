//! Focus-measure benchmarks (issue 23 target: the eight spatial measures on a
//! 256 x 256 8-bit frame in <= 25 us on one core; issue 4's was 50 us). On the
//! development machine (AMD EPYC with AVX2, two cores, other builds running):
//! 25-28 us best of 2000 runs and 27-29 us median; the histogram alone
//! (`entropy`) 17-18 us. `scripts/peer-focus.py` computes the same eight with
//! OpenCV on one thread on the same frame, the same bits: 164-168 us best,
//! 174-178 us median.
//!
//! `cargo bench -p zfocus --bench focus`. The frame is deterministic (a seeded
//! LCG: a ramp with a dark disc and noise, like a microscope crop), so runs are
//! comparable.
//!
//! Before criterion's statistics, the binary prints the best of many runs of each
//! kernel: on a shared machine (other builds running) the median includes time
//! the process spent descheduled, while the minimum is what the code costs.

use std::hint::black_box;
use std::time::{Duration, Instant};

use criterion::{criterion_group, Criterion};
use zfocus::rng::Lcg;
use zfocus::vision::{
    entropy, entropy_map, measure_spatial, FocusMeter, GrayImage, LocateConfig, Roi, RoiTracker,
    SpatialMeasures, TrackerConfig,
};

const W: usize = 256;
const H: usize = 256;

/// A 256 x 256 frame: a ramp, a darker disc of radius 60 and +-8 of noise.
fn frame_u8() -> Vec<u8> {
    let mut rng = Lcg::new(42);
    (0..W * H)
        .map(|i| {
            let (x, y) = ((i % W) as f64, (i / W) as f64);
            let disc = if (x - 128.0).powi(2) + (y - 120.0).powi(2) < 3600.0 {
                -90.0
            } else {
                0.0
            };
            let noise = f64::from(rng.next_u32() >> 28) - 8.0;
            (150.0 + 0.2 * x - 0.1 * y + disc + noise).clamp(0.0, 255.0) as u8
        })
        .collect()
}

fn bench(c: &mut Criterion) {
    let px = frame_u8();
    let img = GrayImage::new_u8(W, H, &px).unwrap();
    let px16: Vec<u16> = px.iter().map(|&v| u16::from(v) << 4).collect();
    let img16 = GrayImage::new_u16(W, H, &px16).unwrap();

    let mut g = c.benchmark_group("focus_256x256");
    g.bench_function("spatial8_u8", |b| {
        b.iter(|| measure_spatial(black_box(&img)).unwrap())
    });
    g.bench_function("spatial8_u16", |b| {
        b.iter(|| measure_spatial(black_box(&img16)).unwrap())
    });
    g.bench_function("entropy_u8", |b| {
        b.iter(|| entropy(black_box(&img)).unwrap())
    });
    let mut meter = FocusMeter::new();
    g.bench_function("spectral_u8", |b| {
        b.iter(|| meter.spectral(black_box(&img)).unwrap())
    });
    g.bench_function("all9_u8", |b| {
        b.iter(|| meter.measure_all(black_box(&img)).unwrap())
    });
    g.finish();

    let mut g = c.benchmark_group("vision_256x256");
    g.bench_function("entropy_map_9x9", |b| {
        b.iter(|| entropy_map(black_box(&img), 9).unwrap())
    });
    let cfg = TrackerConfig {
        crop_width: 128,
        crop_height: 128,
        initial: Some(Roi::new(0, 0, W, H)),
        locate: LocateConfig::default(),
    };
    g.bench_function("locate_and_crop", |b| {
        b.iter(|| RoiTracker::new(cfg).track(black_box(&img)).unwrap().crop)
    });
    g.finish();
}

/// Best and median of `runs` calls of `f`.
fn best_of<R>(runs: usize, mut f: impl FnMut() -> R) -> (Duration, Duration) {
    let mut times: Vec<Duration> = (0..runs)
        .map(|_| {
            let t = Instant::now();
            black_box(f());
            t.elapsed()
        })
        .collect();
    times.sort_unstable();
    (
        times.first().copied().unwrap_or_default(),
        times.get(runs / 2).copied().unwrap_or_default(),
    )
}

/// The frame's checksum and its eight spatial measures, to hold beside those of
/// `scripts/peer-focus.py` (the same frame, made again there): `f64`'s `Debug` and
/// Python's `repr` both print the shortest text that reads back to the same bits.
fn print_measures(px: &[u8], m: &SpatialMeasures) {
    let checksum: u64 = px.iter().zip(1u64..).map(|(&p, i)| i * u64::from(p)).sum();
    println!("frame {W} x {H}, checksum {checksum} (sum of (i + 1) * p_i):");
    let rows = [
        ("entropy", m.entropy),
        ("gray_variance", m.gray_variance),
        ("normalized_variance", m.normalized_variance),
        ("laplacian_variance", m.laplacian_variance),
        ("modified_laplacian", m.modified_laplacian),
        ("tenengrad", m.tenengrad),
        ("brenner", m.brenner),
        ("vollath_f4", m.vollath_f4),
    ];
    for (name, v) in rows {
        println!("  {name:<20} {v:?}");
    }
}

/// The best-of figures (see the crate doc), with the median of the same runs.
fn print_best_of() {
    let px = frame_u8();
    let img = GrayImage::new_u8(W, H, &px).unwrap();
    print_measures(&px, &measure_spatial(&img).unwrap());
    let px16: Vec<u16> = px.iter().map(|&v| u16::from(v) << 4).collect();
    let img16 = GrayImage::new_u16(W, H, &px16).unwrap();
    let mut meter = FocusMeter::new();
    let runs = 2000;
    let line = |name: &str, (best, median): (Duration, Duration), note: &str| {
        let us = |d: Duration| d.as_secs_f64() * 1e6;
        println!(
            "  {name:<31} {:8.1} us   median {:8.1} us{note}",
            us(best),
            us(median)
        );
    };
    println!("best of {runs} runs, 256 x 256 frame:");
    line(
        "eight spatial measures, 8-bit",
        best_of(runs, || measure_spatial(&img).unwrap()),
        " (target <= 25 us)",
    );
    line(
        "eight spatial measures, 16-bit",
        best_of(runs, || measure_spatial(&img16).unwrap()),
        "",
    );
    line(
        "entropy alone, 8-bit",
        best_of(runs, || entropy(&img).unwrap()),
        "",
    );
    line(
        "spectral, 8-bit",
        best_of(runs / 4, || meter.spectral(&img).unwrap()),
        "",
    );
    line(
        "all nine, 8-bit",
        best_of(runs / 4, || meter.measure_all(&img).unwrap()),
        "",
    );
    line(
        "entropy map 9x9, 8-bit",
        best_of(50, || entropy_map(&img, 9).unwrap()),
        "",
    );
}

criterion_group!(benches, bench);

fn main() {
    // Only when benchmarking (not under `cargo test --benches`, which passes no `--bench`).
    if std::env::args().any(|a| a == "--bench") {
        print_best_of();
    }
    benches();
    Criterion::default().configure_from_args().final_summary();
}
