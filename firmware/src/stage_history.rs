//! Where the piezo was: a fixed-capacity, piecewise-linear history of its setpoint.
//!
//! A camera frame is exposed some milliseconds before its depth measurement arrives, and the
//! stage may have moved in between. The controller records the piezo setpoint after every
//! change ([`StageHistory::observe`]); the history keeps the knots of the path (a hold is two
//! knots, a constant-speed slew is two knots however many updates it took) and answers
//! [`StagePath::position_nm_at`] for any time it still covers, by linear interpolation.
//! This module knows nothing of the filter or the piezo driver.

use heapless::Deque;

use crate::time::Instant;

/// A stage position as a function of time.
pub trait StagePath {
    /// The position at `t`, nm; `None` if `t` is older than what is known.
    fn position_nm_at(&self, t: Instant) -> Option<f32>;
}

/// Knots of the piezo path, at most `N` (the oldest are dropped).
#[derive(Clone, Debug)]
pub struct StageHistory<const N: usize> {
    knots: Deque<(Instant, i32), N>,
    /// Last time the newest knot's position was observed (the path is flat until then).
    last_seen: Instant,
}

impl<const N: usize> Default for StageHistory<N> {
    fn default() -> Self {
        Self::new()
    }
}

impl<const N: usize> StageHistory<N> {
    /// Slope deviation (nm) below which a new point extends the last segment rather than
    /// starting a new one: the piezo's slew rounds each update down to whole nanometres.
    const MERGE_TOLERANCE_NM: i64 = 2;

    /// An empty history.
    pub const fn new() -> Self {
        StageHistory {
            knots: Deque::new(),
            last_seen: Instant::from_micros(0),
        }
    }

    /// Number of knots kept.
    pub fn len(&self) -> usize {
        self.knots.len()
    }

    /// Whether nothing was observed yet.
    pub fn is_empty(&self) -> bool {
        self.knots.is_empty()
    }

    /// Oldest time the history covers.
    pub fn oldest(&self) -> Option<Instant> {
        self.knots.front().map(|k| k.0)
    }

    /// Records that the stage was at `position_nm` at `now`. Calls must come in time order;
    /// an older `now` is ignored.
    pub fn observe(&mut self, now: Instant, position_nm: i32) {
        let Some(&(t_last, p_last)) = self.knots.back() else {
            self.push(now, position_nm);
            self.last_seen = now;
            return;
        };
        if now < self.last_seen || now < t_last {
            return;
        }
        if position_nm == p_last {
            self.last_seen = now;
            return;
        }
        if self.last_seen > t_last {
            // The hold ended at the last observation: a knot there, then the new segment.
            self.push(self.last_seen, p_last);
        } else if self.extends_last_segment(now, position_nm) {
            let _ = self.knots.pop_back();
        }
        self.push(now, position_nm);
        self.last_seen = now;
    }

    /// Whether `(now, position)` lies on the line through the last two knots (and moves).
    fn extends_last_segment(&self, now: Instant, position_nm: i32) -> bool {
        let n = self.knots.len();
        if n < 2 {
            return false;
        }
        let (Some(&(ta, pa)), Some(&(tb, pb))) = (self.knots.iter().nth(n - 2), self.knots.back())
        else {
            return false;
        };
        let span = i64::try_from((tb - ta).as_micros()).unwrap_or(i64::MAX);
        let ahead = i64::try_from((now - tb).as_micros()).unwrap_or(i64::MAX);
        if span == 0 || pa == pb {
            return false;
        }
        let rise = i64::from(pb) - i64::from(pa);
        // Predicted position on the line, in i128 so no product overflows.
        let predicted = i128::from(pb) + i128::from(rise) * i128::from(ahead) / i128::from(span);
        (i128::from(position_nm) - predicted).abs() <= i128::from(Self::MERGE_TOLERANCE_NM)
    }

    fn push(&mut self, t: Instant, p: i32) {
        if self.knots.is_full() {
            let _ = self.knots.pop_front();
        }
        let _ = self.knots.push_back((t, p));
    }
}

impl<const N: usize> StagePath for StageHistory<N> {
    fn position_nm_at(&self, t: Instant) -> Option<f32> {
        let &(t0, p0) = self.knots.front()?;
        if t < t0 {
            return None;
        }
        let mut prev = (t0, p0);
        for &(tk, pk) in self.knots.iter() {
            if t <= tk {
                let span = (tk - prev.0).as_micros();
                if span == 0 {
                    return Some(pk as f32);
                }
                let frac = (t - prev.0).as_micros() as f32 / span as f32;
                let rise = (i64::from(pk) - i64::from(prev.1)) as f32;
                return Some(prev.1 as f32 + rise * frac);
            }
            prev = (tk, pk);
        }
        Some(prev.1 as f32)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn at(us: u64) -> Instant {
        Instant::from_micros(us)
    }

    #[test]
    fn a_hold_then_a_slew_is_three_knots() {
        let mut h = StageHistory::<8>::new();
        h.observe(at(0), 1_000);
        // Held until 10 ms, then a 1 mm/s slew in 100 us updates to 11 um at 20 ms, then held.
        for k in 1..=100u64 {
            h.observe(at(k * 100), 1_000);
        }
        for k in 1..=100u64 {
            h.observe(at(10_000 + k * 100), 1_000 + 100 * k as i32);
        }
        h.observe(at(30_000), 11_000);
        assert_eq!(h.len(), 3, "{:?}", h.knots);
        assert_eq!(h.position_nm_at(at(5_000)), Some(1_000.0));
        assert_eq!(h.position_nm_at(at(10_000)), Some(1_000.0));
        assert_eq!(h.position_nm_at(at(15_050)), Some(6_050.0));
        assert_eq!(h.position_nm_at(at(25_000)), Some(11_000.0));
        // Later than anything observed: where it was last seen.
        assert_eq!(h.position_nm_at(at(90_000)), Some(11_000.0));
        // Back to 1 um at once: the hold's end gets a knot.
        h.observe(at(40_000), 1_000);
        assert_eq!(h.len(), 5);
        assert_eq!(h.position_nm_at(at(30_000)), Some(11_000.0));
        assert_eq!(h.position_nm_at(at(35_000)), Some(6_000.0));
    }

    #[test]
    fn old_times_fall_out_of_a_full_history() {
        let mut h = StageHistory::<4>::new();
        assert_eq!(h.position_nm_at(at(0)), None);
        // Alternate between two positions every ms: every observation is a knot.
        for k in 0..10u64 {
            h.observe(at(k * 1_000), if k % 2 == 0 { 0 } else { 100 });
        }
        assert_eq!(h.len(), 4);
        assert_eq!(h.oldest(), Some(at(6_000)));
        assert_eq!(h.position_nm_at(at(5_999)), None);
        assert_eq!(h.position_nm_at(at(6_500)), Some(50.0));
        assert_eq!(h.position_nm_at(at(9_000)), Some(100.0));
    }

    #[test]
    fn out_of_order_observations_are_ignored() {
        let mut h = StageHistory::<4>::new();
        h.observe(at(1_000), 5);
        h.observe(at(500), 7);
        assert_eq!(h.len(), 1);
        assert_eq!(h.position_nm_at(at(2_000)), Some(5.0));
        assert_eq!(h.position_nm_at(at(999)), None);
    }
}
