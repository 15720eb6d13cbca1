//! Offline depth fusion replayed: the controller's own Kalman filter
//! (`zfocus_firmware::DepthFusion`, paper 1, eqs. 10-11; the firmware's `fusion` module)
//! run over a recorded CSV of per-frame depth measurements, so a filter can be tuned on the desk
//! and the numbers are the ones the controller would compute.
//!
//! Input columns (a header, one row per frame; others ignored):
//! - `time_s`: exposure time of the frame, s (increasing);
//! - `depth_um`: the measured defocus, um (e.g. `zfocus analyze`'s output);
//! - `sigma_um`: its standard deviation, um (> 0);
//! - `stage_um` (optional): the stage position at exposure, um; the filter
//!   treats its changes as a known control input. Without it the stage is
//!   taken as still;
//! - `truth_um` (optional): the true defocus, for the RMSE figures;
//! - `frame` (optional): the frame index (default: the row number).
//!
//! This module owns the CSV and the bookkeeping around the firmware filter;
//! the filter itself is the firmware's.

use std::path::{Path, PathBuf};

use serde::Serialize;
use zfocus_firmware::{DepthFusion, FrameMeasurement, Instant, StagePath};
use zfocus_protocol::{FilterTuning, MeasurementKind};

/// A CSV that cannot be fused; every variant names the file and the line.
#[derive(Debug, thiserror::Error)]
#[error("{}: {detail}", path.display())]
pub struct FuseError {
    /// The file.
    pub path: PathBuf,
    /// What is wrong.
    pub detail: String,
}

/// One recorded frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Recorded {
    /// Frame index.
    pub frame: usize,
    /// Exposure time, s.
    pub time_s: f64,
    /// Measured defocus, um.
    pub depth_um: f64,
    /// Its standard deviation, um.
    pub sigma_um: f64,
    /// Stage position at exposure, um (0 when not recorded).
    pub stage_um: f64,
    /// True defocus, um, where known.
    pub truth_um: Option<f64>,
}

/// Reads the measurements CSV at `path` (columns in the module docs).
pub fn read_measurements(path: &Path) -> Result<Vec<Recorded>, FuseError> {
    read_measurements_with(path, "sigma_um")
}

/// [`read_measurements`] with the sigma taken from the column `sigma_column` (e.g.
/// `analyze --out`'s `measurement_sigma_um`).
pub fn read_measurements_with(path: &Path, sigma_column: &str) -> Result<Vec<Recorded>, FuseError> {
    let err = |detail: String| FuseError {
        path: path.to_owned(),
        detail,
    };
    let table = crate::table::Table::read(path).map_err(|e| err(e.to_string()))?;
    let col = |n: &str| table.column(n);
    let need = |n: &str| {
        col(n).ok_or_else(|| {
            err(format!(
                "no column {n:?}; needed: time_s, depth_um, {sigma_column} (optional: stage_um, truth_um, frame); the header is {:?}",
                table.header_text()
            ))
        })
    };
    let (ti, di, si) = (need("time_s")?, need("depth_um")?, need(sigma_column)?);
    let (stage_i, truth_i, frame_i) = (col("stage_um"), col("truth_um"), col("frame"));
    let mut out: Vec<Recorded> = Vec::new();
    for row in table.rows() {
        let line_no = row.line();
        let num = |i: usize, name: &str| {
            row.number(i, name)
                .map_err(|d| err(format!("line {line_no}: {d}")))
        };
        let time_s = num(ti, "time_s")?;
        let sigma_um = num(si, sigma_column)?;
        if sigma_um <= 0.0 {
            return Err(err(format!(
                "line {line_no}: {sigma_column} = {sigma_um} must be > 0"
            )));
        }
        if let Some(prev) = out.last() {
            if time_s < prev.time_s {
                return Err(err(format!(
                    "line {line_no}: time_s = {time_s} is earlier than the row before ({}); rows must be in time order",
                    prev.time_s
                )));
            }
        }
        let truth_um = match truth_i {
            // An empty cell: no truth for this frame.
            Some(i) if !row.cell(i).is_empty() => Some(num(i, "truth_um")?),
            _ => None,
        };
        let frame = match frame_i {
            Some(i) => row.cell(i).parse::<usize>().map_err(|_| {
                err(format!(
                    "line {line_no}: frame = {:?} is not a frame index",
                    row.cell(i)
                ))
            })?,
            None => out.len(),
        };
        out.push(Recorded {
            frame,
            time_s,
            depth_um: num(di, "depth_um")?,
            sigma_um,
            stage_um: match stage_i {
                Some(i) => num(i, "stage_um")?,
                None => 0.0,
            },
            truth_um,
        });
    }
    if out.is_empty() {
        return Err(err("no rows after the header".into()));
    }
    Ok(out)
}

/// The recorded stage path: linear between the frames' positions.
pub(crate) struct RecordedStage<'a> {
    /// `(time us, position nm)`, in time order.
    knots: &'a [(u64, f32)],
}

impl<'a> RecordedStage<'a> {
    /// The path through `knots`, `(time us, position nm)` in time order.
    pub(crate) fn new(knots: &'a [(u64, f32)]) -> Self {
        RecordedStage { knots }
    }
}

impl StagePath for RecordedStage<'_> {
    fn position_nm_at(&self, t: Instant) -> Option<f32> {
        let t = t.as_micros();
        let first = self.knots.first()?;
        if t < first.0 {
            return None;
        }
        let i = self.knots.partition_point(|k| k.0 <= t);
        if i >= self.knots.len() {
            return self.knots.last().map(|k| k.1);
        }
        let (a, b) = (self.knots[i - 1], self.knots[i]);
        let f = (t - a.0) as f32 / (b.0 - a.0).max(1) as f32;
        Some(a.1 + f * (b.1 - a.1))
    }
}

/// One fused frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Fused {
    /// Frame index.
    pub frame: usize,
    /// Exposure time, s.
    pub time_s: f64,
    /// The measurement, um.
    pub raw_um: f64,
    /// The filtered defocus at this frame, um (`None` before the filter starts).
    pub fused_um: Option<f64>,
    /// Its standard deviation, um.
    pub fused_sigma_um: Option<f64>,
    /// The filtered rate of the object's own defocus change, um/s.
    pub rate_um_per_s: Option<f64>,
    /// `fused`, or why the filter rejected the measurement (`outlier`, ...).
    pub status: &'static str,
    /// True defocus, um, where known.
    pub truth_um: Option<f64>,
    /// The estimate once the gate's verdict on the frame is settled ([`settle`]), um.
    pub settled_um: Option<f64>,
}

/// Figures of a fused run.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct FuseSummary {
    /// Frames.
    pub frames: usize,
    /// Measurements fused.
    pub accepted: u32,
    /// Measurements beyond the gate.
    pub outliers: u32,
    /// Measurements rejected for other reasons.
    pub invalid: u32,
    /// Times the filter re-acquired after a run of gate rejections.
    pub reacquisitions: u32,
    /// The longest run of consecutive measurements beyond the gate.
    pub longest_rejection_run: usize,
    /// RMSE of the raw measurements against truth, um.
    pub raw_rmse_um: Option<f64>,
    /// RMSE of the fused estimate against truth, um (frames where it exists).
    pub fused_rmse_um: Option<f64>,
    /// Gate rejections the next estimate reversed ([`settle`]: a step, not an outlier).
    pub reversed: usize,
    /// RMSE of the settled estimate against truth, um.
    pub settled_rmse_um: Option<f64>,
}

/// One frame as [`settle`] reads it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Verdict {
    /// The frame's measurement, um (NaN if it had none).
    pub raw_um: f64,
    /// The filter's estimate after the frame, um (`None` before it started).
    pub estimate_um: Option<f64>,
    /// The filter did not follow the frame's measurement: the gate rejected it, or it went
    /// out as one the filter could not trust (`track`'s `out_of_range`: beyond the
    /// calibration, with the GP's own sigma, ten times over).
    pub undecided: bool,
}

/// How many frames back [`settle`] reaches from the frame that decides: the default
/// `reacquire_after` (a step's rejections are decided within it). Older frames of a long
/// undecided run (an object out of the calibration for a while, whose depths were
/// guesses) keep the filter's estimate.
pub const SETTLE_LAG_FRAMES: usize = 2;

/// Each frame's estimate once the gate's verdict on it is settled, and how many verdicts
/// were reversed: a retrodiction of the gate's decisions (the idea of a fixed-lag
/// smoother, an estimate given a few frames after its own; Bar-Shalom, Li and
/// Kirubarajan 2001, *Estimation with Applications to Tracking and Navigation*, on
/// smoothing), whose lag is the run of rejections (one frame at a step), at most
/// [`SETTLE_LAG_FRAMES`].
///
/// On the frame it arrives, a measurement beyond the gate is either an outlier or the
/// first frame of a step, and nothing in that one frame tells them apart: the gate
/// rejects it, which keeps a lone outlier out of the estimate, and the filter's estimate
/// for that frame is its prediction. The next frame the gate lets through (fused,
/// possibly with the manoeuvre's inflated noise, or re-acquired on) decides: if the
/// filter's estimate there lies nearer the rejected measurement than the rejected frame's
/// prediction, the object moved (a step, a turn) and the frame settles at its
/// measurement; otherwise the rejection stands and the frame keeps the filter's estimate
/// (an outlier). A frame the filter could not trust ([`Verdict::undecided`] without a
/// rejection: `track`'s out-of-range frames, whose sigma keeps them from moving the
/// estimate) waits for the same decision, with the run it belongs to. Frames the gate
/// accepted keep the filter's estimate, and so does a run that nothing after it
/// decides. What the controller acts on is the
/// filter's estimate on the frame; this one is for the record (`track`, `fuse`).
pub fn settle(frames: &[Verdict]) -> (Vec<Option<f64>>, usize) {
    let mut out: Vec<Option<f64>> = frames.iter().map(|f| f.estimate_um).collect();
    let mut reversed = 0;
    let mut run_start = None;
    for (i, f) in frames.iter().enumerate() {
        if f.undecided {
            run_start.get_or_insert(i);
            continue;
        }
        let (Some(start), Some(next)) = (run_start.take(), f.estimate_um) else {
            continue;
        };
        let from = start.max(i.saturating_sub(SETTLE_LAG_FRAMES));
        for (j, r) in frames.iter().enumerate().take(i).skip(from) {
            if let Some(e) = r.estimate_um {
                if r.raw_um.is_finite() && (next - r.raw_um).abs() < (next - e).abs() {
                    out[j] = Some(r.raw_um);
                    reversed += 1;
                }
            }
        }
    }
    (out, reversed)
}

/// Runs the firmware's filter over `rows` with `tuning`; each measurement is
/// fused as it would be on arrival right after its exposure.
pub fn fuse(rows: &[Recorded], tuning: FilterTuning) -> (Vec<Fused>, FuseSummary) {
    let t0 = rows.first().map_or(0.0, |r| r.time_s);
    // Controller time starts at 1 s so that nothing is at the clock's origin.
    let us = |t: f64| 1_000_000 + ((t - t0) * 1e6).round() as u64;
    let knots: Vec<(u64, f32)> = rows
        .iter()
        .map(|r| (us(r.time_s), (r.stage_um * 1000.0) as f32))
        .collect();
    let stage = RecordedStage { knots: &knots };
    let mut fusion = DepthFusion::new(tuning);
    let mut out = Vec::with_capacity(rows.len());
    for r in rows {
        let t = Instant::from_micros(us(r.time_s));
        let sigma_nm = r.sigma_um * 1000.0;
        let m = FrameMeasurement {
            frame_time: t,
            kind: MeasurementKind::Absolute,
            value_nm: (r.depth_um * 1000.0) as f32,
            variance_nm2: (sigma_nm * sigma_nm) as f32,
        };
        let status = match fusion.fuse(&m, &stage, t) {
            Ok(()) => "fused",
            Err(why) => why.name(),
        };
        let started = fusion.time().is_some();
        let [d, v] = fusion.filter().state();
        let p = fusion.filter().covariance();
        out.push(Fused {
            frame: r.frame,
            time_s: r.time_s,
            raw_um: r.depth_um,
            fused_um: started.then(|| f64::from(d) / 1000.0),
            fused_sigma_um: started.then(|| f64::from(p[0][0].max(0.0)).sqrt() / 1000.0),
            rate_um_per_s: started.then(|| f64::from(v) / 1000.0),
            status,
            truth_um: r.truth_um,
            settled_um: None,
        });
    }
    let verdicts: Vec<Verdict> = out
        .iter()
        .map(|f| Verdict {
            raw_um: f.raw_um,
            estimate_um: f.fused_um,
            undecided: f.status == "outlier",
        })
        .collect();
    let (settled, reversed) = settle(&verdicts);
    for (f, s) in out.iter_mut().zip(settled) {
        f.settled_um = s;
    }
    let stats = fusion.filter().stats();
    let (mut run, mut longest_rejection_run) = (0usize, 0usize);
    for f in &out {
        run = if f.status == "outlier" { run + 1 } else { 0 };
        longest_rejection_run = longest_rejection_run.max(run);
    }
    let rmse = |f: &dyn Fn(&Fused) -> Option<(f64, f64)>| {
        let e: Vec<f64> = out.iter().filter_map(f).map(|(a, b)| a - b).collect();
        (!e.is_empty()).then(|| (e.iter().map(|x| x * x).sum::<f64>() / e.len() as f64).sqrt())
    };
    let summary = FuseSummary {
        frames: out.len(),
        accepted: stats.accepted,
        outliers: stats.outliers,
        invalid: stats.invalid,
        reacquisitions: stats.reacquisitions,
        longest_rejection_run,
        raw_rmse_um: rmse(&|f| Some((f.raw_um, f.truth_um?))),
        fused_rmse_um: rmse(&|f| Some((f.fused_um?, f.truth_um?))),
        reversed,
        settled_rmse_um: rmse(&|f| Some((f.settled_um?, f.truth_um?))),
    };
    (out, summary)
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::rng::SplitMix64;

    fn sine_rows(sigma: f64, stage: impl Fn(f64) -> f64) -> Vec<Recorded> {
        let mut rng = SplitMix64::new(7);
        (0..1500)
            .map(|i| {
                let t = i as f64 / 50.0;
                let truth = 2.0 * (2.0 * std::f64::consts::PI * t / 5.0).sin() + stage(t);
                Recorded {
                    frame: i,
                    time_s: t,
                    depth_um: truth + sigma * rng.normal(),
                    sigma_um: sigma,
                    stage_um: stage(t),
                    truth_um: Some(truth),
                }
            })
            .collect()
    }

    #[test]
    fn the_filter_beats_the_raw_measurements_on_a_sine() {
        let rows = sine_rows(0.1, |_| 0.0);
        let (fused, s) = fuse(&rows, zfocus_firmware::default_filter_tuning());
        assert_eq!(fused.len(), 1500);
        assert_eq!(s.accepted, 1500, "{s:?}");
        let (raw, f) = (s.raw_rmse_um.unwrap(), s.fused_rmse_um.unwrap());
        assert!((raw - 0.1).abs() < 0.01, "raw RMSE {raw}");
        assert!(f < 0.7 * raw, "fused RMSE {f} vs raw {raw}");
        // The rate follows the sine's derivative, 2 um * 2 pi / 5 s = 2.5 um/s peak. Checked
        // with issue 5's filter (q = 1e6, no manoeuvre compensation): issue 16's default
        // follows turns within a frame, and at this 0.1 um noise (8x the rig's) its rate
        // estimate swings to 7.5 um/s at times.
        let issue5 = FilterTuning {
            process_noise_nm2_per_s3: 1.0e6,
            manoeuvre_noise_factor: 1.0,
            reacquire_after: 0,
            ..zfocus_firmware::default_filter_tuning()
        };
        let (fused, _) = fuse(&rows, issue5);
        let peak = fused
            .iter()
            .filter_map(|r| r.rate_um_per_s)
            .skip(100)
            .fold(0.0f64, |a, v| a.max(v.abs()));
        assert!((peak - 2.513).abs() < 0.6, "peak rate {peak}");
    }

    #[test]
    fn stage_motion_is_a_known_input() {
        // The stage ramps 1 um/s; defocus includes it. With the stage column the filter
        // attributes the ramp to the stage and the object's own rate stays the sine's.
        let rows = sine_rows(0.05, |t| t);
        let (fused, s) = fuse(&rows, zfocus_firmware::default_filter_tuning());
        assert!(
            s.fused_rmse_um.unwrap() < 0.7 * s.raw_rmse_um.unwrap(),
            "{s:?}"
        );
        let mean_rate: f64 = fused
            .iter()
            .skip(250)
            .filter_map(|r| r.rate_um_per_s)
            .sum::<f64>()
            / (fused.len() - 250) as f64;
        assert!(
            mean_rate.abs() < 0.1,
            "mean own rate {mean_rate} um/s (the stage's is 1)"
        );
    }

    #[test]
    fn an_outlier_is_rejected_and_counted() {
        let mut rows = sine_rows(0.05, |_| 0.0);
        rows[700].depth_um += 5.0;
        let (fused, s) = fuse(&rows, zfocus_firmware::default_filter_tuning());
        assert_eq!(s.outliers, 1);
        assert_eq!(fused[700].status, "outlier");
        let e = (fused[700].fused_um.unwrap() - fused[700].truth_um.unwrap()).abs();
        assert!(e < 0.2, "the outlier moved the estimate by {e} um");
        // The next frame agrees with the filter, not with the outlier: the rejection stands
        // and the settled estimate keeps the filter's.
        assert_eq!(s.reversed, 0, "{s:?}");
        assert_eq!(fused[700].settled_um, fused[700].fused_um);
        assert!(
            s.settled_rmse_um.unwrap() < 0.7 * s.raw_rmse_um.unwrap(),
            "{s:?}"
        );
    }

    #[test]
    fn settle_reverses_only_the_rejections_the_next_estimate_confirms() {
        let v = |raw_um: f64, estimate_um: f64, undecided: bool| Verdict {
            raw_um,
            estimate_um: Some(estimate_um),
            undecided,
        };
        let frames = [
            v(0.0, 0.0, false),
            // Rejected below the prediction, then twice above it; the filter then follows
            // the upper level: the two agree with it, the first does not.
            v(-0.9, 0.0, true),
            v(0.5, 0.0, true),
            v(0.52, 0.0, true),
            v(0.51, 0.51, false),
            // A lone rejection the next estimate does not follow: an outlier.
            v(2.0, 0.51, true),
            v(0.5, 0.5, false),
            // A step the filter followed at once on the next frame (no re-acquisition).
            v(0.7, 0.5, true),
            v(0.69, 0.66, false),
            // Four undecided frames whose measurements all agree with what decides them:
            // only the last SETTLE_LAG_FRAMES are reached.
            v(1.0, 0.66, true),
            v(1.0, 0.66, true),
            v(1.0, 0.66, true),
            v(1.0, 0.66, true),
            v(1.0, 1.0, false),
            // A run at the end that nothing decides.
            v(3.0, 1.0, true),
        ];
        let (settled, reversed) = settle(&frames);
        assert_eq!(SETTLE_LAG_FRAMES, 2);
        assert_eq!(reversed, 5);
        let want = [
            0.0, 0.0, 0.5, 0.52, 0.51, 0.51, 0.5, 0.7, 0.66, 0.66, 0.66, 1.0, 1.0, 1.0, 1.0,
        ];
        for (i, (s, w)) in settled.iter().zip(want).enumerate() {
            assert_eq!(*s, Some(w), "frame {i}");
        }
        // Before the filter starts there is nothing to settle on.
        let none = Verdict {
            raw_um: 1.0,
            estimate_um: None,
            undecided: true,
        };
        assert_eq!(
            settle(&[none, v(1.0, 1.0, false)]),
            (vec![None, Some(1.0)], 0)
        );
    }

    #[test]
    fn issue16_a_half_um_step_through_fuse_is_reacquired_within_five_frames() {
        // Issue 16: the filter of issue 5 stayed blind for 11 frames after this step.
        let mut rng = SplitMix64::new(16);
        let rows: Vec<Recorded> = (0..200)
            .map(|i| {
                let truth = if i >= 100 { 0.5 } else { 0.0 };
                Recorded {
                    frame: i,
                    time_s: i as f64 / 50.0,
                    depth_um: truth + 0.012 * rng.normal(),
                    sigma_um: 0.02,
                    stage_um: 0.0,
                    truth_um: Some(truth),
                }
            })
            .collect();
        let (fused, s) = fuse(&rows, zfocus_firmware::default_filter_tuning());
        assert!(s.longest_rejection_run <= 5, "{s:?}");
        assert_eq!(s.reacquisitions, 1, "{s:?}");
        for f in &fused[105..] {
            let e = (f.fused_um.unwrap() - f.truth_um.unwrap()).abs();
            assert!(e < 0.05, "frame {}: error {e} um", f.frame);
        }
        // The step's first frame is the gate's rejection (the filter's estimate there is
        // its prediction, 0.5 um off); the filter's estimate on the next frame settles it at
        // its measurement, and the settled estimate beats the raw one.
        assert_eq!(fused[100].status, "outlier");
        assert!(
            (fused[100].fused_um.unwrap() - 0.5).abs() > 0.45,
            "{:?}",
            fused[100]
        );
        assert!(
            (fused[100].settled_um.unwrap() - 0.5).abs() < 0.05,
            "{:?}",
            fused[100]
        );
        assert_eq!(s.reversed, 1, "{s:?}");
        let (raw, settled) = (s.raw_rmse_um.unwrap(), s.settled_rmse_um.unwrap());
        assert!(s.fused_rmse_um.unwrap() > 2.0 * raw, "{s:?}");
        assert!(settled < raw, "settled {settled} vs raw {raw}");
    }

    #[test]
    fn bad_csvs_name_the_line() {
        let dir = std::env::temp_dir().join(format!("zfocus-fuse-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let cases = [
            ("a.csv", "time_s,depth_um\n0,1\n", "no column \"sigma_um\""),
            (
                "b.csv",
                "time_s,depth_um,sigma_um\n0,1,0\n",
                "line 2: sigma_um = 0 must be > 0",
            ),
            (
                "c.csv",
                "time_s,depth_um,sigma_um\n0,x,1\n",
                "line 2: depth_um = \"x\" is not a number",
            ),
            (
                "d.csv",
                "time_s,depth_um,sigma_um\n1,1,1\n0,1,1\n",
                "line 3: time_s = 0 is earlier",
            ),
            ("e.csv", "time_s,depth_um,sigma_um\n0,inf,1\n", "not finite"),
            ("f.csv", "time_s,depth_um,sigma_um\n", "no rows"),
            (
                "g.csv",
                "frame,time_s,depth_um,sigma_um\n-1,0,1,1\n",
                "line 2: frame = \"-1\" is not a frame index",
            ),
            (
                "h.csv",
                "time_s,depth_um,sigma_um\n0,1\n",
                "line 2: 2 fields",
            ),
        ];
        for (name, text, want) in cases {
            let p = dir.join(name);
            std::fs::write(&p, text).unwrap();
            let e = read_measurements(&p).unwrap_err().to_string();
            assert!(e.contains(want) && e.contains(name), "{name}: {e}");
        }
        let p = dir.join("ok.csv");
        std::fs::write(
            &p,
            "frame,time_s,depth_um,sigma_um,truth_um\n0,0,1,0.1,\n1,0.02,1.1,0.1,1\n",
        )
        .unwrap();
        let rows = read_measurements(&p).unwrap();
        assert_eq!(rows.len(), 2);
        assert_eq!(rows[0].truth_um, None);
        assert_eq!(rows[1].truth_um, Some(1.0));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
