//! Gaussian-process depth regression benchmarks (issue 4 targets: fit with
//! n = 1000, d = 4 in <= 3 s with several starts; prediction with n = 1000:
//! mean <= 15 us, mean + sigma <= 100 us). `mean_sigma_bounded` is the range check's
//! question (issue 23): the mean, the measurement sigma and whether the latent sigma is
//! within a limit, without eq. 9's variance where 48 neighbours certify it.
//!
//! `cargo bench -p zfocus --bench gpr` (add `-- fit_unscreened` for the fit
//! without screening, which takes a few minutes). The data are a seeded
//! synthetic focus sweep (four focus-measure-like curves of the defocus over
//! +-3 um plus measurement noise), so runs are comparable. At the end the
//! bench prints the fit's log marginal likelihood and evaluation counts.

use std::hint::black_box;
use std::time::{Duration, Instant};

use criterion::{criterion_group, criterion_main, Criterion};
use zfocus::depth::{FitOptions, GpModel};
use zfocus::rng::SplitMix64;

/// Four focus-measure-like features of the defocus `z` (um), with 1 %
/// measurement noise: two peaked (Laplacian-variance-like, Tenengrad-like)
/// and two asymmetric (entropy-like, modified-Laplacian-like) so the sign of
/// the defocus is recoverable. The same function as in
/// `host/tests/data/gpr_reference.py`.
fn focus_features(z: f64, rng: &mut SplitMix64) -> [f64; 4] {
    let f = [
        (-z * z / 2.0).exp(),
        1.0 / (1.0 + (z / 1.5).powi(2)),
        0.6 + 0.3 * (z / 1.2).tanh(),
        0.5 + 0.2 * z / 3.0 + 0.1 * (-(z - 1.0).powi(2)).exp(),
    ];
    f.map(|v| v + 0.01 * rng.normal())
}

fn sweep(n: usize, seed: u64) -> (Vec<[f64; 4]>, Vec<f64>) {
    let mut rng = SplitMix64::new(seed);
    let z: Vec<f64> = (0..n).map(|_| -3.0 + 6.0 * rng.next_f64()).collect();
    let x = z.iter().map(|&z| focus_features(z, &mut rng)).collect();
    (x, z)
}

fn bench(c: &mut Criterion) {
    let (x, z) = sweep(1000, 1);
    let opts = FitOptions::default();

    let mut g = c.benchmark_group("gpr_fit_n1000_d4");
    g.sample_size(10);
    g.measurement_time(Duration::from_secs(30));
    g.bench_function("fit_5_starts", |b| {
        b.iter(|| GpModel::fit(black_box(&x), black_box(&z), &opts).unwrap())
    });
    let unscreened = FitOptions {
        screen_points: None,
        ..FitOptions::default()
    };
    g.bench_function("fit_unscreened_5_starts", |b| {
        b.iter(|| GpModel::fit(black_box(&x), black_box(&z), &unscreened).unwrap())
    });
    g.finish();

    let model = GpModel::fit(&x, &z, &opts).unwrap();
    let (q, _) = sweep(64, 2);
    let mut g = c.benchmark_group("gpr_predict_n1000_d4");
    let mut i = 0;
    g.bench_function("mean", |b| {
        b.iter(|| {
            i = (i + 1) % q.len();
            model.predict_mean(black_box(&q[i])).unwrap()
        })
    });
    g.bench_function("mean_sigma", |b| {
        b.iter(|| {
            i = (i + 1) % q.len();
            model.predict(black_box(&q[i])).unwrap()
        })
    });
    // The range check's question (issue 23): is the latent sigma within 3 x the largest
    // between neighbouring training points? Answered from 48 neighbours where it can be.
    let largest = zfocus::depth::CalibrationRange::new(&model, Default::default())
        .unwrap()
        .in_range_sigma_f();
    let certified = q
        .iter()
        .filter(|x| {
            matches!(
                model.predict_bounded(&x[..], 3.0 * largest).unwrap(),
                zfocus::depth::Bounded::Within { .. }
            )
        })
        .count();
    println!(
        "bounded: {certified} of {} queries certified within 3 x the in-range latent sigma",
        q.len()
    );
    g.bench_function("mean_sigma_bounded", |b| {
        b.iter(|| {
            i = (i + 1) % q.len();
            model
                .predict_bounded(black_box(&q[i]), 3.0 * largest)
                .unwrap()
        })
    });
    g.bench_function("mean_sigma_batch64", |b| {
        b.iter(|| model.predict_batch(black_box(&q)).unwrap())
    });
    let mut fast = model.clone();
    let t = Instant::now();
    fast.prepare_fast_variance().unwrap();
    println!(
        "fast variance: eigendecomposition {:.3} s, {} of {} eigenvectors kept",
        t.elapsed().as_secs_f64(),
        fast.fast_variance_rank().unwrap(),
        fast.len()
    );
    g.bench_function("mean_sigma_fast", |b| {
        b.iter(|| {
            i = (i + 1) % q.len();
            fast.predict(black_box(&q[i])).unwrap()
        })
    });
    g.finish();

    let mut g = c.benchmark_group("gpr_lml_n1000_d4");
    g.sample_size(20);
    let h = model.hyperparameters().clone();
    g.bench_function("one_evaluation", |b| {
        b.iter(|| model.log_marginal_likelihood_at(black_box(&h)).unwrap())
    });
    g.finish();

    // Figures for the report: quality and cost of the two fits.
    for (name, o) in [("screened", &opts), ("unscreened", &unscreened)] {
        let t = Instant::now();
        let m = GpModel::fit(&x, &z, o).unwrap();
        let r = m.fit_report();
        println!(
            "gpr fit {name}: {:.2} s, log marginal likelihood {:.6}, {} evaluations, {} gradients, {:?}",
            t.elapsed().as_secs_f64(),
            m.log_marginal_likelihood(),
            r.evaluations,
            r.gradient_evaluations,
            m.hyperparameters()
        );
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
