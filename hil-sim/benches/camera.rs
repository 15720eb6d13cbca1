//! Render times of the simulated microscope camera (issue 3): one frame of a 256 x 256
//! platform (100x) and of an 800 x 800 pipette (4x), per-scene precomputation excluded
//! from the per-frame figures and printed on its own (median of a few runs).
//!
//! `cargo bench -p zfocus-hil-sim --bench camera`

use std::hint::black_box;
use std::time::{Duration, Instant};

use criterion::{criterion_group, criterion_main, Criterion};
use zfocus_hil_sim::camera::{Microscope, Pose, RawImage, Scene, SceneRenderer};

fn renderer(name: &str) -> SceneRenderer {
    let scene = Scene::by_name(name).expect("known scene");
    let camera = Microscope::new(scene.camera_config()).expect("valid preset");
    SceneRenderer::new(scene, &camera).expect("scene renders")
}

/// Median wall time of building the renderer (the multi-slice precomputation).
fn precompute_median(name: &str, runs: usize) -> Duration {
    let mut times: Vec<Duration> = (0..runs)
        .map(|_| {
            let t = Instant::now();
            black_box(renderer(name));
            t.elapsed()
        })
        .collect();
    times.sort();
    times[runs / 2]
}

/// CPU seconds used by this process so far (all threads), from `/proc/self/stat`
/// (Linux; `None` elsewhere). Unlike wall time it hardly moves when other jobs share
/// the machine.
fn cpu_s() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    let fields: Vec<&str> = stat.rsplit(')').next()?.split_whitespace().collect();
    let ticks: f64 = fields.get(11)?.parse::<f64>().ok()? + fields.get(12)?.parse::<f64>().ok()?;
    Some(ticks / 100.0)
}

/// Mean CPU and wall time per frame over `frames` frames.
fn per_frame(r: &mut SceneRenderer, frames: usize, step_um: f64) -> (Option<f64>, f64) {
    let mut frame = empty_frame();
    let (c0, t0) = (cpu_s(), Instant::now());
    for k in 0..frames {
        r.render_into(k as f64 * step_um, None, k as u64, &mut frame)
            .expect("renders");
    }
    let wall = t0.elapsed().as_secs_f64() / frames as f64;
    let cpu = c0.zip(cpu_s()).map(|(a, b)| (b - a) / frames as f64);
    (cpu, wall)
}

fn empty_frame() -> RawImage {
    RawImage {
        width: 0,
        height: 0,
        bit_depth: 0,
        pixels: Vec::new(),
    }
}

fn bench_frames(c: &mut Criterion) {
    for (name, runs) in [("platform-a", 5), ("robot-a", 5), ("pipette", 3)] {
        let camera = Scene::by_name(name).expect("known scene").camera_config();
        println!(
            "precompute {name} ({}x{}, {} source points): median of {runs}: {:.1} ms",
            camera.width_px,
            camera.height_px,
            camera.source_points,
            precompute_median(name, runs).as_secs_f64() * 1e3
        );
    }

    for (name, frames, step) in [("platform-a", 300, 0.01), ("pipette", 30, 5.0)] {
        let (cpu, wall) = per_frame(&mut renderer(name), frames, step);
        match cpu {
            Some(cpu) => println!(
                "{name}: {frames} frames: {:.2} ms wall, {:.2} ms CPU (all threads) per frame",
                wall * 1e3,
                cpu * 1e3
            ),
            None => println!(
                "{name}: {frames} frames: {:.2} ms wall per frame",
                wall * 1e3
            ),
        }
    }

    let mut group = c.benchmark_group("camera");
    group.sample_size(20);

    let mut platform = renderer("platform-a");
    let mut frame = empty_frame();
    let mut k = 0u64;
    group.bench_function("render platform-a 256x256", |b| {
        b.iter(|| {
            k += 1;
            let d = -3.0 + 0.01 * (k % 600) as f64;
            platform
                .render_into(black_box(d), None, k, &mut frame)
                .expect("renders");
            black_box(&frame);
        })
    });

    // A robot at a fixed pose: no re-precomputation inside the loop.
    let mut robot = renderer("robot-a");
    let pose = Some(Pose {
        pitch_deg: 20.0,
        roll_deg: 10.0,
        yaw_deg: 30.0,
    });
    robot
        .render_into(0.0, pose, 0, &mut frame)
        .expect("renders");
    group.bench_function("render robot-a 256x256 (posed)", |b| {
        b.iter(|| {
            k += 1;
            let d = -2.0 + 0.01 * (k % 400) as f64;
            robot
                .render_into(black_box(d), pose, k, &mut frame)
                .expect("renders");
            black_box(&frame);
        })
    });

    let mut pipette = renderer("pipette");
    group.sample_size(10);
    group.bench_function("render pipette 800x800", |b| {
        b.iter(|| {
            k += 1;
            let d = -120.0 + (k % 240) as f64;
            pipette
                .render_into(black_box(d), None, k, &mut frame)
                .expect("renders");
            black_box(&frame);
        })
    });
    group.finish();
}

criterion_group!(benches, bench_frames);
criterion_main!(benches);
