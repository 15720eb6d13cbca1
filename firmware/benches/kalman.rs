//! Cost of the depth filter per frame: one predict + one update, and one whole
//! `DepthFusion::fuse` (time checks, stage-history lookups, predict, update).
//!
//! Run: `cargo bench -p zfocus-firmware --bench kalman`. Issue 5's target: <= 1 us; issue
//! 20's: the nalgebra filter within 1.5x of the hand-written one it replaced, timed here
//! beside it (`tests/reference/kalman_v1.rs`).

#[path = "../tests/reference/kalman_v1.rs"]
mod v1;

use criterion::{criterion_group, criterion_main, Criterion};
use std::hint::black_box;
use zfocus_firmware::{
    default_filter_tuning, DepthFusion, FrameMeasurement, Instant, KalmanFilter, StageHistory,
    STAGE_HISTORY_KNOTS,
};
use zfocus_protocol::MeasurementKind;

fn bench(c: &mut Criterion) {
    let mut f = KalmanFilter::new(default_filter_tuning());
    f.start(1_000.0, 2_500.0).expect("valid");
    let mut k = 0u32;
    c.bench_function("kalman predict + update (nalgebra)", |b| {
        b.iter(|| {
            k = k.wrapping_add(1);
            // A small deterministic wobble so the update is never trivially zero.
            let z = 1_000.0 + (k % 7) as f32;
            f.predict(black_box(0.01), black_box(0.0));
            black_box(f.update_absolute(black_box(z), black_box(2_500.0)))
        })
    });

    let mut f = v1::KalmanFilter::new(default_filter_tuning());
    f.start(1_000.0, 2_500.0).expect("valid");
    let mut k = 0u32;
    c.bench_function(
        "kalman predict + update (hand-written 2x2, before issue 20)",
        |b| {
            b.iter(|| {
                k = k.wrapping_add(1);
                let z = 1_000.0 + (k % 7) as f32;
                f.predict(black_box(0.01), black_box(0.0));
                black_box(f.update_absolute(black_box(z), black_box(2_500.0)))
            })
        },
    );

    // A full history (a slew every 5 ms), and a measurement 3 ms old, every time in order.
    let mut history = StageHistory::<STAGE_HISTORY_KNOTS>::new();
    for i in 0..STAGE_HISTORY_KNOTS as u64 {
        history.observe(Instant::from_micros(i * 5_000), (i % 2) as i32 * 100);
    }
    let mut fusion = DepthFusion::new(default_filter_tuning());
    let mut t_us = 200_000u64;
    c.bench_function("fusion fuse (absolute, 48-knot history)", |b| {
        b.iter(|| {
            t_us += 1;
            let m = FrameMeasurement {
                frame_time: Instant::from_micros(t_us - 3_000),
                kind: MeasurementKind::Absolute,
                value_nm: 1_000.0 + (t_us % 7) as f32,
                variance_nm2: 2_500.0,
            };
            black_box(fusion.fuse(black_box(&m), &history, Instant::from_micros(t_us)))
        })
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
