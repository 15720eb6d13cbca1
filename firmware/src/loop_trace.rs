//! Where the controller's share of the frame-to-piezo loop goes: for the last depth
//! measurement, the ticks spent decoding its frame, fusing it, running the lock on
//! the result, and writing the DAC toward the lock's new target, and the controller
//! time at which that write happened.
//!
//! Off unless a board or the simulator installs a [`StageClock`] (a free-running tick
//! counter: the Cortex-M's DWT cycle counter, or the simulator's wall clock in ns);
//! without one the controller reads no clock and records nothing. This module owns the
//! record only; the controller decides where the marks go.

use crate::time::Instant;

/// A free-running, wrapping tick counter (any unit; differences are taken modulo
/// 2^32, so a stage must last less than one wrap).
pub type StageClock = fn() -> u32;

/// The controller's share of one frame's way to the piezo ([`LoopTrace`]'s record of
/// the last measurement).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LoopTrace {
    /// The measured frame's exposure time, µs of controller time (the measurement's
    /// `frame_time_us`); a frame's measurements (absolute and increment) add up here.
    pub frame_time_us: u64,
    /// Controller time at which its (last) measurement's frame was complete.
    pub arrived: Instant,
    /// Ticks decoding the measurement's frame (COBS, CRC, postcard).
    pub decode_ticks: u32,
    /// Ticks in the filter (gate, predict, update: [`crate::DepthFusion::fuse`]).
    pub filter_ticks: u32,
    /// Ticks in the lock (its law and the piezo's new target), zero when no lock is engaged.
    pub lock_ticks: u32,
    /// The first DAC write toward the target the lock set from this frame: controller
    /// time, and its ticks. `None` while not yet written, or when the lock asked for no
    /// move (disengaged, or the target was the setpoint already).
    pub dac: Option<(Instant, u32)>,
    /// Whether that write happened while the measurement was handled (the piezo writes a
    /// move's first step at once): its ticks are then part of `lock_ticks`, and it was
    /// done before the measurement's answer went out.
    pub dac_with_measurement: bool,
    /// Whether the lock set a new piezo target from this frame (so a DAC write follows).
    pub moved: bool,
}

/// The controller's tracer: the clock, the record, and the marks of the stage running.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct Tracer {
    clock: Option<StageClock>,
    /// The frame before the last one's record (its DAC write has usually happened).
    prev: Option<LoopTrace>,
    last: Option<LoopTrace>,
    /// Ticks at which the frame being decoded started (its terminating byte).
    decode_start: u32,
    /// The trace being filled by the request in progress.
    open: Option<LoopTrace>,
    /// Whether the request in progress wrote the DAC toward a new target.
    open_wrote_dac: bool,
}

impl Tracer {
    pub(crate) fn set_clock(&mut self, clock: Option<StageClock>) {
        self.clock = clock;
        self.prev = None;
        self.last = None;
        self.open = None;
    }

    /// Ticks now, if a clock is installed.
    pub(crate) fn ticks(&self) -> Option<u32> {
        self.clock.map(|c| c())
    }

    /// The last measurement's record.
    #[cfg(test)]
    pub(crate) fn last(&self) -> Option<LoopTrace> {
        self.last
    }

    /// The records of the last two frames measured, the older first.
    pub(crate) fn last_two(&self) -> [Option<LoopTrace>; 2] {
        [self.prev, self.last]
    }

    /// The byte that completes a frame is about to be decoded.
    pub(crate) fn frame_start(&mut self) {
        if let Some(t) = self.ticks() {
            self.decode_start = t;
        }
    }

    /// A measurement of the frame exposed at `frame_time_us` was decoded at `now`:
    /// opens its record (or adds to the record of the same frame's first measurement).
    pub(crate) fn measurement(&mut self, frame_time_us: u64, now: Instant) {
        let Some(t) = self.ticks() else {
            return;
        };
        let decode = t.wrapping_sub(self.decode_start);
        let mut trace = match self.last {
            Some(last) if last.frame_time_us == frame_time_us => last,
            last => {
                if last.is_some() {
                    self.prev = last;
                }
                LoopTrace {
                    frame_time_us,
                    arrived: now,
                    decode_ticks: 0,
                    filter_ticks: 0,
                    lock_ticks: 0,
                    dac: None,
                    dac_with_measurement: false,
                    moved: false,
                }
            }
        };
        self.open_wrote_dac = false;
        trace.arrived = now;
        trace.decode_ticks = trace.decode_ticks.wrapping_add(decode);
        self.open = Some(trace);
    }

    /// Adds `ticks` since `from` to the open record's filter (`lock: false`) or lock time.
    pub(crate) fn stage_done(&mut self, from: Option<u32>, lock: bool) {
        let (Some(from), Some(now), Some(open)) = (from, self.ticks(), self.open.as_mut()) else {
            return;
        };
        let d = now.wrapping_sub(from);
        if lock {
            open.lock_ticks = open.lock_ticks.wrapping_add(d);
        } else {
            open.filter_ticks = open.filter_ticks.wrapping_add(d);
        }
    }

    /// The request in progress set a new piezo target (`moved`) or not, and is done.
    pub(crate) fn close(&mut self, moved: bool) {
        if let Some(mut open) = self.open.take() {
            open.moved |= moved;
            if moved && !self.open_wrote_dac {
                open.dac = None;
                open.dac_with_measurement = false;
            }
            self.last = Some(open);
        }
    }

    /// The request in progress wrote the DAC at `now` toward the target it set, taking
    /// the ticks since `from`.
    pub(crate) fn dac_written_with_measurement(&mut self, from: Option<u32>, now: Instant) {
        let (Some(from), Some(t), Some(open)) = (from, self.ticks(), self.open.as_mut()) else {
            return;
        };
        open.dac = Some((now, t.wrapping_sub(from)));
        open.dac_with_measurement = true;
        self.open_wrote_dac = true;
    }

    /// Whether the last record waits for its DAC write.
    pub(crate) fn awaits_dac(&self) -> bool {
        self.last.is_some_and(|l| l.moved && l.dac.is_none())
    }

    /// The DAC was written at `now`, taking the ticks since `from` (the last frame's
    /// write; an older frame whose write never came keeps `dac: None`).
    pub(crate) fn dac_written(&mut self, from: Option<u32>, now: Instant) {
        let (Some(from), Some(t)) = (from, self.ticks()) else {
            return;
        };
        if let Some(last) = self.last.as_mut() {
            if last.moved && last.dac.is_none() {
                last.dac = Some((now, t.wrapping_sub(from)));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use core::sync::atomic::{AtomicU32, Ordering};

    static TICKS: AtomicU32 = AtomicU32::new(0);

    /// Each read moves the clock on by 10 ticks.
    fn clock() -> u32 {
        TICKS.fetch_add(10, Ordering::Relaxed)
    }

    #[test]
    fn without_a_clock_nothing_is_recorded() {
        let mut t = Tracer::default();
        t.frame_start();
        t.measurement(5, Instant::from_micros(7));
        t.close(true);
        assert_eq!(t.last(), None);
        assert!(!t.awaits_dac());
    }

    #[test]
    fn stages_add_up_per_frame_and_the_dac_write_closes_the_record() {
        let mut t = Tracer::default();
        t.set_clock(Some(clock));
        t.frame_start(); // read 1
        t.measurement(5, Instant::from_micros(100)); // read 2: decode 10
        let f = t.ticks(); // read 3
        t.stage_done(f, false); // read 4: filter 10
        let l = t.ticks(); // 5
        t.stage_done(l, true); // 6: lock 10
        t.close(false);
        let first = t.last().unwrap();
        assert_eq!(
            (first.decode_ticks, first.filter_ticks, first.lock_ticks),
            (10, 10, 10)
        );
        assert!(!t.awaits_dac(), "no move, no write to wait for");
        // The same frame's increment: adds to the record, and this one moves the piezo.
        t.frame_start();
        t.measurement(5, Instant::from_micros(110));
        let f = t.ticks();
        t.stage_done(f, false);
        t.close(true);
        let second = t.last().unwrap();
        assert_eq!((second.decode_ticks, second.filter_ticks), (20, 20));
        assert_eq!(second.arrived, Instant::from_micros(110));
        assert!(t.awaits_dac());
        let d = t.ticks();
        t.dac_written(d, Instant::from_micros(200));
        assert_eq!(t.last().unwrap().dac, Some((Instant::from_micros(200), 10)));
        // Only the first write counts.
        t.dac_written(d, Instant::from_micros(300));
        assert_eq!(t.last().unwrap().dac.unwrap().0, Instant::from_micros(200));
        // The next frame starts a new record.
        t.frame_start();
        t.measurement(6, Instant::from_micros(400));
        t.close(false);
        assert_eq!(t.last().unwrap().frame_time_us, 6);
        assert_eq!(t.last().unwrap().filter_ticks, 0);
        let [older, newer] = t.last_two();
        assert_eq!(older.unwrap().frame_time_us, 5);
        assert_eq!(older.unwrap().dac.unwrap().0, Instant::from_micros(200));
        assert_eq!(newer.unwrap().frame_time_us, 6);
    }

    #[test]
    fn a_write_with_the_measurement_closes_the_record_at_once() {
        let mut t = Tracer::default();
        t.set_clock(Some(clock));
        t.frame_start();
        t.measurement(9, Instant::from_micros(500));
        let d = t.ticks();
        t.dac_written_with_measurement(d, Instant::from_micros(500));
        t.close(true);
        let r = t.last().unwrap();
        assert!(r.moved && r.dac_with_measurement);
        assert_eq!(r.dac, Some((Instant::from_micros(500), 10)));
        assert!(!t.awaits_dac(), "the write is done");
        // The same frame's increment moves the piezo again but waits for a tick: that
        // write is the one awaited.
        t.frame_start();
        t.measurement(9, Instant::from_micros(510));
        t.close(true);
        assert!(t.awaits_dac());
        assert!(!t.last().unwrap().dac_with_measurement);
    }
}
