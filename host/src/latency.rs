//! The loop's latency budget (issue 23): from the moment a frame is available to the
//! host until the controller has applied the resulting piezo command, split into its
//! stages, with the median, p99 and max of each over a run (`zfocus track --latency`).
//!
//! The host's stages come from [`FrameTimings`] (its wall clock): locating the object,
//! the focus measures, the CNN, the GPR's estimate, and the link's encode, write, wait
//! and decode. The controller's come from its [`LoopTrace`], which the simulated rig
//! reads on the same machine's wall clock: decoding the measurement's frame, the filter,
//! the lock, and the DAC write toward the lock's new target. The link's own share is the
//! host's write and wait less the controller's work inside them (the pty both ways and
//! the rig thread's wake-ups). The piezo writes a move's first step when the lock sets
//! its target, inside the measurement's request (since issue 23; before, it waited for
//! its next setpoint update, `update_period_us` = 100 µs later). A write that still
//! waits for an update tick (a controller that does not write at once) has that wait
//! measured on the rig's clock.
//!
//! So, per frame:
//! - `to_ack` = frame available -> the controller's answer to its last measurement in
//!   (wall clock; the controller's decode, filter and lock are inside it);
//! - `applied` = frame available -> piezo command applied, the budget's figure: `to_ack`
//!   when the DAC was written with the measurement (the write came before the answer,
//!   so this bounds it from above), else `to_ack` + the wait for the update tick (rig
//!   clock) + the DAC write (wall clock).
//!
//! This module owns the arithmetic and the report's shape; the measuring is done where
//! the time is spent (the estimator, the link, the controller).

use serde::Serialize;
use zfocus_firmware::LoopTrace;

use crate::track::FrameTimings;

/// The median, p99 and max of the finite values of `v` (NaN each when there are none).
pub fn spread(v: &[f64]) -> [f64; 3] {
    let mut s: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
    if s.is_empty() {
        return [f64::NAN; 3];
    }
    s.sort_by(f64::total_cmp);
    let at = |q: f64| s[((s.len() - 1) as f64 * q).round() as usize];
    [at(0.5), at(0.99), s[s.len() - 1]]
}

/// One stage's spread over a run, µs.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StageSpread {
    /// The stage.
    pub stage: &'static str,
    /// Which clock: `host` (the host's wall clock), `controller` (the simulated
    /// controller's work, on the same machine's wall clock) or `rig` (simulated time).
    pub clock: &'static str,
    /// Median, µs.
    pub median_us: f64,
    /// 99th percentile, µs.
    pub p99_us: f64,
    /// Largest, µs.
    pub max_us: f64,
}

/// The loop's latency over a run ([`LatencyReport::new`]).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LatencyReport {
    /// Frames in the report (those whose measurements went out).
    pub frames: usize,
    /// Frames whose controller record was read (the simulated rig; 0 on hardware,
    /// where the controller's stages are inside `link`).
    pub frames_with_controller: usize,
    /// Frames whose lock set a new piezo target (those with a DAC write to wait for).
    pub frames_moving_the_piezo: usize,
    /// Each stage, in the loop's order.
    pub stages: Vec<StageSpread>,
    /// Frame available -> the controller's answer to its last measurement, µs (host).
    pub to_ack: StageSpread,
    /// Frame available -> piezo command applied, µs: `to_ack` + the wait for the update
    /// tick + the DAC write, over the frames that moved the piezo (`None` without any).
    pub applied: Option<StageSpread>,
}

/// A stage's per-frame values (µs; NaN where a frame has none).
struct Column {
    stage: &'static str,
    clock: &'static str,
    us: Vec<f64>,
}

impl Column {
    fn spread(&self) -> StageSpread {
        let [median_us, p99_us, max_us] = spread(&self.us);
        StageSpread {
            stage: self.stage,
            clock: self.clock,
            median_us,
            p99_us,
            max_us,
        }
    }
}

fn us(d: std::time::Duration) -> f64 {
    d.as_secs_f64() * 1e6
}

impl LatencyReport {
    /// The report over `frames`: each frame's host timings, and the controller's record
    /// of it where one was read. The controller's ticks are nanoseconds (the simulated
    /// rig's stage clock). Frames that sent no measurement are left out.
    pub fn new(frames: &[(FrameTimings, Option<LoopTrace>)]) -> LatencyReport {
        let frames: Vec<_> = frames.iter().filter(|(h, _)| h.measurements > 0).collect();
        let col = |stage, clock, f: &dyn Fn(&FrameTimings, Option<&LoopTrace>) -> f64| Column {
            stage,
            clock,
            us: frames.iter().map(|(h, c)| f(h, c.as_ref())).collect(),
        };
        let ns = |t: u32| f64::from(t) / 1e3;
        let link = |h: &FrameTimings, f: fn(&crate::link::LinkTimings) -> f64| {
            h.link.as_ref().map_or(f64::NAN, f)
        };
        let controller = |c: Option<&LoopTrace>| {
            c.map(|c| ns(c.decode_ticks) + ns(c.filter_ticks) + ns(c.lock_ticks))
        };
        // The update tick's wait and the DAC write, for frames whose lock moved the piezo.
        let tick_wait = |c: Option<&LoopTrace>| {
            c.and_then(|c| c.dac.map(|(at, _)| (at - c.arrived).as_micros() as f64))
                .unwrap_or(f64::NAN)
        };
        let dac_write = |c: Option<&LoopTrace>| {
            c.and_then(|c| c.dac.map(|(_, t)| ns(t)))
                .unwrap_or(f64::NAN)
        };
        let columns = [
            col("locate", "host", &|h, _| us(h.estimate.locate)),
            col("measure", "host", &|h, _| us(h.estimate.measure)),
            col("cnn", "host", &|h, _| us(h.estimate.cnn)),
            col("estimate", "host", &|h, _| us(h.estimate.estimate)),
            col("encode", "host", &|h, _| link(h, |l| us(l.encode))),
            // The write and the wait: the controller may start on the frame before the
            // host's write has returned, so they are one stage.
            col("link", "host", &|h, c| {
                link(h, |l| us(l.send + l.wait)) - controller(c).unwrap_or(0.0)
            }),
            col("decode (controller)", "controller", &|_, c| {
                c.map_or(f64::NAN, |c| ns(c.decode_ticks))
            }),
            col("filter", "controller", &|_, c| {
                c.map_or(f64::NAN, |c| ns(c.filter_ticks))
            }),
            col("lock", "controller", &|_, c| {
                c.map_or(f64::NAN, |c| ns(c.lock_ticks))
            }),
            col("decode (host)", "host", &|h, _| link(h, |l| us(l.decode))),
            col("update tick", "rig", &|_, c| tick_wait(c)),
            col("DAC write", "controller", &|_, c| dac_write(c)),
        ];
        let to_ack = col("frame available -> ack", "host", &|h, _| us(h.acked));
        let applied = col(
            "frame available -> piezo applied",
            "host+rig",
            &|h, c| match c {
                Some(c) if c.dac.is_some() && c.dac_with_measurement => us(h.acked),
                _ => us(h.acked) + tick_wait(c) + dac_write(c),
            },
        );
        let moving = applied.us.iter().filter(|v| v.is_finite()).count();
        LatencyReport {
            frames: frames.len(),
            frames_with_controller: frames.iter().filter(|(_, c)| c.is_some()).count(),
            frames_moving_the_piezo: moving,
            // A stage no frame went through (the CNN on the GPR path) is left out.
            stages: columns
                .iter()
                .filter(|c| c.us.iter().any(|v| v.is_finite() && *v > 0.0))
                .map(Column::spread)
                .collect(),
            to_ack: to_ack.spread(),
            applied: (moving > 0).then(|| applied.spread()),
        }
    }

    /// The report as a table, one stage per line.
    pub fn table(&self) -> String {
        use std::fmt::Write as _;
        let mut s = String::new();
        let _ = writeln!(
            s,
            "  {:<34} {:<10} {:>9} {:>9} {:>9}",
            "stage", "clock", "median us", "p99 us", "max us"
        );
        let line = |s: &mut String, r: &StageSpread| {
            let _ = writeln!(
                s,
                "  {:<34} {:<10} {:>9.1} {:>9.1} {:>9.1}",
                r.stage, r.clock, r.median_us, r.p99_us, r.max_us
            );
        };
        for r in &self.stages {
            line(&mut s, r);
        }
        line(&mut s, &self.to_ack);
        if let Some(a) = &self.applied {
            line(&mut s, a);
        }
        let _ = write!(
            s,
            "  ({} frames; the controller's record read for {}; {} moved the piezo)",
            self.frames, self.frames_with_controller, self.frames_moving_the_piezo
        );
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::hybrid::EstimateTimings;
    use crate::link::LinkTimings;
    use std::time::Duration;
    use zfocus_firmware::Instant;

    fn frame(i: u64, moved: bool) -> (FrameTimings, Option<LoopTrace>) {
        let us = Duration::from_micros;
        let host = FrameTimings {
            frame_time_us: 1000 * i,
            estimate: EstimateTimings {
                locate: us(10),
                measure: us(20 + i),
                cnn: Duration::ZERO,
                estimate: us(5),
            },
            link: Some(LinkTimings {
                encode: us(1),
                send: us(2),
                wait: us(30),
                decode: us(1),
            }),
            measurements: 1,
            acked: us(70 + i),
            paused: us(900),
        };
        let arrived = Instant::from_micros(1000 * i + 3000);
        let trace = LoopTrace {
            frame_time_us: 1000 * i,
            arrived,
            decode_ticks: 1000,
            filter_ticks: 2000,
            lock_ticks: 3000,
            dac: moved.then(|| (arrived + zfocus_firmware::Duration::from_micros(100), 500)),
            dac_with_measurement: false,
            moved,
        };
        (host, Some(trace))
    }

    #[test]
    fn spread_is_median_p99_and_max_of_the_finite_values() {
        let v: Vec<f64> = (1..=100).map(f64::from).chain([f64::NAN]).collect();
        assert_eq!(spread(&v), [51.0, 99.0, 100.0]);
        assert!(spread(&[f64::NAN]).iter().all(|v| v.is_nan()));
    }

    #[test]
    fn stages_split_the_wait_and_the_applied_figure_adds_the_tick_and_the_write() {
        // Frames 0..=10; the even ones moved the piezo.
        let frames: Vec<_> = (0..=10).map(|i| frame(i, i % 2 == 0)).collect();
        let r = LatencyReport::new(&frames);
        assert_eq!(
            (
                r.frames,
                r.frames_with_controller,
                r.frames_moving_the_piezo
            ),
            (11, 11, 6)
        );
        let stage = |name: &str| r.stages.iter().find(|s| s.stage == name).cloned();
        assert!(stage("cnn").is_none(), "no frame ran the CNN");
        assert_eq!(stage("measure").unwrap().median_us, 25.0);
        assert_eq!(stage("measure").unwrap().max_us, 30.0);
        // The host wrote for 2 us and waited 30, of which the controller worked 1 + 2 + 3.
        assert_eq!(stage("link").unwrap().median_us, 26.0);
        assert_eq!(stage("filter").unwrap().median_us, 2.0);
        assert_eq!(stage("update tick").unwrap().median_us, 100.0);
        assert_eq!(stage("DAC write").unwrap().median_us, 0.5);
        assert_eq!(r.to_ack.median_us, 75.0);
        // Applied over the moving frames 0, 2, .., 10: 70 + i + 100.5.
        let applied = r.applied.clone().unwrap();
        assert_eq!(applied.median_us, 70.0 + 6.0 + 100.5);
        assert_eq!(applied.max_us, 70.0 + 10.0 + 100.5);
        assert!(r.table().contains("frame available -> piezo applied"));
    }

    #[test]
    fn a_dac_write_with_the_measurement_is_applied_by_the_ack() {
        // Written while the measurement was handled: no update tick, and the write's
        // ticks are inside the lock's and the ack's.
        let frames: Vec<_> = (0..=10)
            .map(|i| {
                let (h, c) = frame(i, true);
                let c = c.map(|c| LoopTrace {
                    dac: Some((c.arrived, 500)),
                    dac_with_measurement: true,
                    ..c
                });
                (h, c)
            })
            .collect();
        let r = LatencyReport::new(&frames);
        let stage = |name: &str| r.stages.iter().find(|s| s.stage == name).cloned();
        assert!(stage("update tick").is_none(), "no frame waited for a tick");
        assert_eq!(stage("DAC write").unwrap().median_us, 0.5);
        let applied = r.applied.clone().unwrap();
        assert_eq!((applied.median_us, applied.max_us), (75.0, 80.0));
        assert_eq!(r.frames_moving_the_piezo, 11);
    }

    #[test]
    fn without_the_controller_s_record_the_link_is_the_whole_wait() {
        let frames: Vec<_> = (0..5)
            .map(|i| {
                let (h, _) = frame(i, true);
                (h, None)
            })
            .collect();
        let r = LatencyReport::new(&frames);
        assert_eq!(r.frames_with_controller, 0);
        assert!(r.applied.is_none(), "no DAC write is known");
        let link = r.stages.iter().find(|s| s.stage == "link").unwrap();
        assert_eq!(link.median_us, 32.0);
        assert!(r.stages.iter().all(|s| s.clock != "controller"));
    }

    #[test]
    fn frames_that_sent_nothing_are_left_out() {
        let mut frames: Vec<_> = (0..3).map(|i| frame(i, false)).collect();
        frames[1].0.measurements = 0;
        assert_eq!(LatencyReport::new(&frames).frames, 2);
    }
}
