//! What `track` and `fuse` share: the filter tuning from the command line, and the
//! report plots of a depth trace (depth against time, the residuals' histogram).

use std::path::{Path, PathBuf};

use zfocus::replay::Fused;
use zfocus::report::{Band, Chart, Mark, Series};

/// The plots `track --report` writes (`fuse --report`: the first two).
pub const TRACE_REPORT: &[&str] = &["depth_vs_time", "residual_histogram", "piezo_vs_time"];

/// Which of the controller's depth filters runs (`FilterTuning::imm`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum FilterModel {
    /// `cv` for the focus lock or with --process-noise, otherwise `imm`.
    Auto,
    /// Paper 1's constant-velocity filter, with manoeuvre compensation (the controller's
    /// boot filter).
    Cv,
    /// Interacting multiple models: constant acceleration, constant velocity and random
    /// walk, weighed frame by frame by how well each predicts.
    Imm,
}

/// The depth filter's model, as `track` and `fuse` take it.
#[derive(Debug, Clone, clap::Args)]
pub struct FilterModelArgs {
    /// The depth filter: imm (constant acceleration, constant velocity and random walk,
    /// mixed frame by frame: the better tracker, README "Tracking"), cv (paper 1's
    /// constant velocity: the lock's, whose correction needs its rate), or auto: cv with
    /// --lock or --process-noise, imm otherwise.
    #[arg(long = "filter", value_enum, default_value_t = FilterModel::Auto)]
    pub filter: FilterModel,
    /// --filter imm: white-jerk spectral density of its constant-acceleration model,
    /// nm^2/s^5 (default 1e8).
    #[arg(long, value_name = "J")]
    pub jerk_noise: Option<f32>,
    /// --filter imm: white-acceleration spectral density of its constant-velocity model,
    /// nm^2/s^3 (default 3e8; --process-noise is the cv filter's).
    #[arg(long, value_name = "Q")]
    pub velocity_noise: Option<f32>,
    /// --filter imm: white-rate spectral density of its random-walk model, nm^2/s
    /// (default 3e5: a 77 nm RMS step per 20 ms frame).
    #[arg(long, value_name = "W")]
    pub walk_noise: Option<f32>,
    /// --filter imm: probability that the motion keeps its model from one frame to the
    /// next, in (1/3, 1) (default 0.9).
    #[arg(long, value_name = "P")]
    pub stay_probability: Option<f32>,
}

impl FilterModelArgs {
    /// Whether any of the IMM's own flags is given.
    fn tunes_imm(&self) -> bool {
        self.jerk_noise.is_some()
            || self.velocity_noise.is_some()
            || self.walk_noise.is_some()
            || self.stay_probability.is_some()
    }

    /// The model that runs: `auto` resolved (cv for the lock or a --process-noise, imm
    /// otherwise; the IMM's own flags ask for imm).
    pub fn resolved(&self, lock: bool, process_noise: bool) -> FilterModel {
        match self.filter {
            FilterModel::Auto if self.tunes_imm() => FilterModel::Imm,
            FilterModel::Auto if lock || process_noise => FilterModel::Cv,
            FilterModel::Auto => FilterModel::Imm,
            m => m,
        }
    }
}

/// The controller's default filter tuning with `--process-noise`, `--gate-sigma` and the
/// filter model applied (`lock`: for the focus lock), checked as the firmware checks it.
pub fn tuning(
    q: Option<f32>,
    gate: Option<f32>,
    model: &FilterModelArgs,
    lock: bool,
) -> anyhow::Result<zfocus_protocol::FilterTuning> {
    let mut t = zfocus_firmware::default_filter_tuning();
    if let Some(q) = q {
        t.process_noise_nm2_per_s3 = q;
    }
    if let Some(g) = gate {
        t.gate_sigma = g;
    }
    match model.resolved(lock, q.is_some()) {
        FilterModel::Cv | FilterModel::Auto => {
            if model.tunes_imm() {
                anyhow::bail!(
                    "--jerk-noise, --velocity-noise, --walk-noise and --stay-probability tune the IMM (--filter imm)"
                );
            }
            t.imm = None;
        }
        FilterModel::Imm => {
            if q.is_some() {
                anyhow::bail!(
                    "--process-noise tunes the cv filter (--filter cv); the IMM's constant-velocity model takes --velocity-noise"
                );
            }
            let mut imm = t.imm.unwrap_or_else(zfocus_firmware::default_imm_tuning);
            if let Some(j) = model.jerk_noise {
                imm.jerk_noise_nm2_per_s5 = j;
            }
            if let Some(q) = model.velocity_noise {
                imm.velocity_noise_nm2_per_s3 = q;
            }
            if let Some(w) = model.walk_noise {
                imm.walk_noise_nm2_per_s = w;
            }
            if let Some(p) = model.stay_probability {
                imm.stay_probability = p;
            }
            t.imm = Some(imm);
        }
    }
    zfocus_firmware::validate_filter_tuning(&t).map_err(|field| {
        anyhow::anyhow!(
            "filter tuning: {} is out of range (--process-noise, --gate-sigma and the IMM's noises must be finite and > 0, --stay-probability in (1/3, 1))",
            field.name()
        )
    })?;
    Ok(t)
}

/// The tuning to send when it differs from the controller's boot tuning; `None` leaves
/// the controller's own.
pub fn requested_tuning(
    q: Option<f32>,
    model: &FilterModelArgs,
    lock: bool,
) -> anyhow::Result<Option<zfocus_protocol::FilterTuning>> {
    let t = tuning(q, None, model, lock)?;
    Ok((t != zfocus_firmware::default_filter_tuning()).then_some(t))
}

/// An optional number as a CSV cell (empty when absent).
pub fn opt(v: Option<f64>) -> String {
    v.map_or_else(String::new, |v| v.to_string())
}

/// One frame of a depth trace, um.
#[derive(Debug, Clone, Copy)]
pub struct TraceRow {
    /// Exposure time, s.
    pub time_s: f64,
    /// True defocus, where known.
    pub truth_um: Option<f64>,
    /// The estimator's depth.
    pub raw_um: f64,
    /// The filter's depth.
    pub fused_um: Option<f64>,
    /// Its standard deviation.
    pub fused_sigma_um: Option<f64>,
    /// The settled depth (`zfocus::replay::settle`), a frame late.
    pub settled_um: Option<f64>,
}

impl TraceRow {
    /// A row of `fuse`'s output.
    pub fn from_fused(f: &Fused) -> TraceRow {
        TraceRow {
            time_s: f.time_s,
            truth_um: f.truth_um,
            raw_um: f.raw_um,
            fused_um: f.fused_um,
            fused_sigma_um: f.fused_sigma_um,
            settled_um: f.settled_um,
        }
    }
}

/// Depth against time (truth, raw, fused with +-2 sigma, and the settled depth where it
/// differs) and residual histograms.
pub fn trace_plots(dir: &Path, rows: &[TraceRow]) -> anyhow::Result<Vec<PathBuf>> {
    let mut series = Vec::new();
    if rows.iter().any(|r| r.truth_um.is_some()) {
        series.push(Series {
            name: "truth".into(),
            points: rows
                .iter()
                .filter_map(|r| Some((r.time_s, r.truth_um?)))
                .collect(),
            mark: Mark::Line,
        });
    }
    series.push(Series::dots(
        "raw",
        rows.iter().map(|r| (r.time_s, r.raw_um)).collect(),
    ));
    series.push(Series {
        name: "fused".into(),
        points: rows
            .iter()
            .filter_map(|r| Some((r.time_s, r.fused_um?)))
            .collect(),
        mark: Mark::Line,
    });
    // Where a frame's verdict was reversed: what the record says a frame later.
    if rows.iter().any(|r| r.settled_um != r.fused_um) {
        series.push(Series {
            name: "settled (a frame late)".into(),
            points: rows
                .iter()
                .filter_map(|r| Some((r.time_s, r.settled_um?)))
                .collect(),
            mark: Mark::Line,
        });
    }
    let band = Band {
        name: "fused +-2 sigma".into(),
        points: rows
            .iter()
            .filter_map(|r| {
                let (f, s) = (r.fused_um?, r.fused_sigma_um?);
                Some((r.time_s, f - 2.0 * s, f + 2.0 * s))
            })
            .collect(),
    };
    let mut out = Chart {
        title: "Depth against time".into(),
        x_label: "time (s)".into(),
        y_label: "defocus (um)".into(),
        series,
        band: Some(band),
    }
    .write(dir, "depth_vs_time")?;
    let raw: Vec<f64> = rows
        .iter()
        .filter_map(|r| Some(r.raw_um - r.truth_um?))
        .collect();
    let fused: Vec<f64> = rows
        .iter()
        .filter_map(|r| Some(r.fused_um? - r.truth_um?))
        .collect();
    if !raw.is_empty() {
        let lim = raw
            .iter()
            .chain(&fused)
            .fold(0.0f64, |a, v| a.max(v.abs()))
            .max(1e-6);
        out.extend(
            Chart::new(
                "Residuals (estimate - truth)",
                "residual (um)",
                "frames per bin",
                vec![
                    Series::line("raw", histogram(&raw, lim, 41)),
                    Series::line("fused", histogram(&fused, lim, 41)),
                ],
            )
            .write(dir, "residual_histogram")?,
        );
    }
    Ok(out)
}

/// Counts of `v` in `bins` equal bins over `-lim..lim`, as (bin centre, count).
fn histogram(v: &[f64], lim: f64, bins: usize) -> Vec<(f64, f64)> {
    let mut counts = vec![0usize; bins];
    let w = 2.0 * lim / bins as f64;
    for x in v {
        let i = (((x + lim) / w).floor().max(0.0) as usize).min(bins - 1);
        counts[i] += 1;
    }
    counts
        .iter()
        .enumerate()
        .map(|(i, &c)| (-lim + (i as f64 + 0.5) * w, c as f64))
        .collect()
}
