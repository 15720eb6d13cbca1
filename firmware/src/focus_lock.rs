//! The focus lock: a state machine and a PI controller with rate feed-forward on the
//! filtered defocus, producing piezo targets.
//!
//! `Idle -> Acquiring -> Locked`, and `Lost` when fused measurements stop for
//! `lost_timeout_us` or `max_outliers` in a row fail the filter's gate; a lost lock holds
//! (the controller stops the piezo where it is) until a measurement is fused again, which
//! re-acquires.
//!
//! An acquisition that does not converge is stopped too (issue 16): if it moves the piezo
//! farther than `max_travel_nm` from where it started without locking
//! ([`LostReason::Travel`]), or its estimated error grows for `lock_frames` corrections in a
//! row ([`LostReason::Diverging`]). Either means the estimate does not follow the piezo
//! (an estimator outside its calibration keeps reporting the same defocus wherever the
//! piezo goes, and the lock would drive the piezo to its soft limit), so more measurements
//! cannot help: such a loss holds until the host engages the lock again. Once locked, the
//! piezo follows the object as far as it moves (a drifting sample legitimately carries it
//! many um); a fall back to acquiring starts a new travel budget from there.
//!
//! **Saturation** (issue 20): when the correction the lock wants lies beyond the focus
//! drive's reach (clipped at a limit) and the error is outside tolerance, the lock enters
//! [`LockState::Saturated`] and says so ([`LockChange::Saturated`]) instead of claiming a
//! lock it cannot hold: the drive holds at its limit, and the lock resumes acquiring as soon
//! as a correction fits again (the object came back within reach).
//!
//! The lock works on the **focus drive**: the piezo, plus the manipulator that carries it
//! when the controller offloads large motion to it (the controller splits each drive target
//! between the two axes and tells the lock the drive's reach). Positions are `i64` nm so
//! that the sum of a 25 mm manipulator and the piezo is exact.
//!
//! Each fused measurement yields one correction:
//!
//! ```text
//! e  = defocus(now) + rate * lookahead + (drive target - drive setpoint) - target defocus
//! I += e * dt                          (|ki I| <= max_step: no wind-up)
//! drive target += clamp(-(kp e + ki I), +-max_step), clamped into the drive's reach
//! ```
//!
//! `e` is the error expected once the piezo has reached its present target, so a slew still
//! in progress is not corrected twice; moving the piezo by `+d` moves the defocus by `+d`, so
//! `kp = 1` cancels the predicted error in one frame. This module computes targets only: it
//! owns no hardware, and the controller applies them through the piezo's slew limit.

use zfocus_protocol::{LockPhase, LockTuning, LostReason, TuningField};

use crate::time::{Duration, Instant};

/// The lock tuning the controller boots with (tuned on the 100 frames/s plant of the tests;
/// `kp` raised for issue 16 on the rig at 50 frames/s: with the filter's rate, a gain
/// above 1 takes out the error a frame of latency leaves on a fast ramp. Residual defocus
/// RMS on a 4 um / 3 s triangle, `track --family --lock`: 0.076 um at 0.8, 0.061 at 1.0,
/// 0.050 at 1.2 (seeds 2 and 3: 0.049), 0 losses of lock throughout; the lookahead at 0,
/// 10 and 20 ms instead gave 0.087, 0.073 and 0.095 um).
pub const fn default_lock_tuning() -> LockTuning {
    LockTuning {
        kp: 1.2,
        ki_per_s: 2.0,
        lookahead_us: 5_000,
        lock_tolerance_nm: 100,
        lock_frames: 3,
        lost_timeout_us: 250_000,
        max_outliers: 10,
        max_step_nm: 5_000,
        // Acquiring from +-3 um (the calibrated range) with the object moving a few um
        // meanwhile stays well inside; a runaway to the soft limit (45 um, issue 16) stops
        // after 10.
        max_travel_nm: 10_000,
        // Issue 20: off unless the rig says its manipulator carries the piezo (on a rig
        // where it holds a pipette, an offload would move the pipette). At 50 um/s an
        // offload move outruns a climbing object tenfold (5 um/s).
        offload_band_nm: 0,
        offload_speed_nm_per_s: 50_000,
    }
}

/// The offload band of a rig whose manipulator carries the piezo (a coarse/fine focus
/// drive), nm: hand over within 10 um of either end of a 100 um piezo's travel. The
/// simulated rig boots with it; [`default_lock_tuning`] has offload off.
pub const COARSE_FINE_OFFLOAD_BAND_NM: u32 = 10_000;

/// Checks the documented ranges of `t`; names the first field out of range.
pub fn validate_lock_tuning(t: &LockTuning) -> Result<(), TuningField> {
    if !(t.kp.is_finite() && t.kp > 0.0 && t.kp <= 1.5) {
        return Err(TuningField::Kp);
    }
    if !(t.ki_per_s.is_finite() && t.ki_per_s >= 0.0) {
        return Err(TuningField::Ki);
    }
    if t.lock_frames == 0 {
        return Err(TuningField::LockFrames);
    }
    if t.lost_timeout_us == 0 {
        return Err(TuningField::LostTimeout);
    }
    if t.max_outliers == 0 {
        return Err(TuningField::MaxOutliers);
    }
    if t.max_step_nm == 0 {
        return Err(TuningField::MaxStep);
    }
    // One full step must not end an acquisition by itself.
    if t.max_travel_nm < t.max_step_nm {
        return Err(TuningField::MaxTravel);
    }
    if t.offload_band_nm > 0 && t.offload_speed_nm_per_s == 0 {
        return Err(TuningField::OffloadSpeed);
    }
    Ok(())
}

/// The lock's state, with what each state needs to know.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LockState {
    /// Not engaged.
    Idle,
    /// Engaged since `since`; `good_frames` consecutive frames were within tolerance.
    Acquiring {
        /// When acquisition started.
        since: Instant,
        /// Consecutive frames within tolerance.
        good_frames: u8,
        /// Drive target when the acquisition made its first correction, nm (`None` before).
        origin_nm: Option<i64>,
        /// Consecutive corrections whose error was 1.5 x the one before or more (and outside
        /// tolerance).
        growing_frames: u8,
    },
    /// Within tolerance since `since`; `bad_frames` consecutive frames were outside it
    /// (`lock_frames` of them fall back to acquiring).
    Locked {
        /// When the lock was reached.
        since: Instant,
        /// Consecutive frames outside tolerance.
        bad_frames: u8,
    },
    /// The object is beyond the drive's reach since `since`: holding at the limit.
    Saturated {
        /// When it saturated.
        since: Instant,
    },
    /// Lost at `since`, for `reason`; holding position.
    Lost {
        /// When it was lost.
        since: Instant,
        /// Why.
        reason: LostReason,
    },
}

/// A transition the host hears about.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LockChange {
    /// Reached [`LockState::Locked`].
    Locked,
    /// Entered [`LockState::Lost`].
    Lost(LostReason),
    /// Entered [`LockState::Saturated`].
    Saturated,
}

/// What the controller knows when a measurement has been fused.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LockInput {
    /// Filtered defocus carried to now (latency and stage motion corrected), nm.
    pub defocus_now_nm: f32,
    /// Filtered rate of the object's own defocus change, nm/s.
    pub rate_nm_per_s: f32,
    /// The filter's standard deviation of that defocus, nm. An estimate less certain than
    /// the lock's tolerance never counts as within it, whatever its value (issue 16: far
    /// outside its calibration the GPR reports about 0 um, "in focus", with a large
    /// sigma; the lock must not call that Locked).
    pub defocus_sigma_nm: f32,
    /// The focus drive's present setpoint, nm (the piezo's, plus the manipulator's position
    /// when the manipulator carries the piezo).
    pub drive_setpoint_nm: i64,
    /// Where the drive is going (or holds), nm.
    pub drive_target_nm: i64,
    /// The drive's reach, nm: the lowest target it can take now.
    pub min_nm: i64,
    /// The drive's reach, nm: the highest target it can take now.
    pub max_nm: i64,
}

/// The focus lock.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FocusLock {
    tuning: LockTuning,
    state: LockState,
    target_defocus_nm: i32,
    /// Integral of the error, nm s.
    integral_nm_s: f32,
    last_fused: Instant,
    outliers_in_row: u8,
    /// The error of the last correction, nm.
    last_error_nm: f32,
}

impl FocusLock {
    /// An idle lock; invalid tuning falls back to [`default_lock_tuning`].
    pub fn new(tuning: LockTuning) -> Self {
        FocusLock {
            tuning: match validate_lock_tuning(&tuning) {
                Ok(()) => tuning,
                Err(_) => default_lock_tuning(),
            },
            state: LockState::Idle,
            target_defocus_nm: 0,
            integral_nm_s: 0.0,
            last_fused: Instant::from_micros(0),
            outliers_in_row: 0,
            last_error_nm: 0.0,
        }
    }

    /// The state.
    pub fn state(&self) -> LockState {
        self.state
    }

    /// The state as the wire reports it, with the reason when lost.
    pub fn phase(&self) -> (LockPhase, Option<LostReason>) {
        match self.state {
            LockState::Idle => (LockPhase::Idle, None),
            LockState::Acquiring { .. } => (LockPhase::Acquiring, None),
            LockState::Locked { .. } => (LockPhase::Locked, None),
            LockState::Saturated { .. } => (LockPhase::Saturated, None),
            LockState::Lost { reason, .. } => (LockPhase::Lost, Some(reason)),
        }
    }

    /// The defocus held, nm.
    pub fn target_defocus_nm(&self) -> i32 {
        self.target_defocus_nm
    }

    /// The error of the last correction, nm.
    pub fn last_error_nm(&self) -> f32 {
        self.last_error_nm
    }

    /// The tuning in use.
    pub fn tuning(&self) -> LockTuning {
        self.tuning
    }

    /// Engaged in any state but `Idle` (host piezo moves are refused).
    pub fn is_engaged(&self) -> bool {
        self.state != LockState::Idle
    }

    /// Acquiring, locked or saturated: driving the piezo, and watching for silence.
    pub fn is_active(&self) -> bool {
        matches!(
            self.state,
            LockState::Acquiring { .. } | LockState::Locked { .. } | LockState::Saturated { .. }
        )
    }

    /// Replaces a valid tuning (the caller validated it).
    pub fn retune(&mut self, tuning: LockTuning) {
        if validate_lock_tuning(&tuning).is_ok() {
            self.tuning = tuning;
        }
    }

    /// Engages at `now`, holding `target_defocus_nm`: acquiring afresh.
    pub fn engage(&mut self, target_defocus_nm: i32, now: Instant) {
        self.target_defocus_nm = target_defocus_nm;
        self.acquire(now);
    }

    /// Releases the lock.
    pub fn release(&mut self) {
        self.state = LockState::Idle;
    }

    fn acquire(&mut self, now: Instant) {
        self.state = LockState::Acquiring {
            since: now,
            good_frames: 0,
            origin_nm: None,
            growing_frames: 0,
        };
        self.integral_nm_s = 0.0;
        self.last_fused = now;
        self.outliers_in_row = 0;
    }

    /// A measurement was fused at `now`: the new drive target (if engaged) and any
    /// transition. A lost lock re-acquires here; a saturated one resumes acquiring once the
    /// correction it wants fits the drive's reach.
    pub fn on_fused(
        &mut self,
        now: Instant,
        input: LockInput,
    ) -> (Option<i64>, Option<LockChange>) {
        match self.state {
            LockState::Idle => return (None, None),
            // The estimate did not follow the piezo: more of the same cannot help.
            LockState::Lost {
                reason: LostReason::Travel | LostReason::Diverging,
                ..
            } => return (None, None),
            LockState::Lost { .. } => self.acquire(now),
            LockState::Acquiring { .. }
            | LockState::Locked { .. }
            | LockState::Saturated { .. } => {}
        }
        let t = self.tuning;
        let dt_s = ((now - self.last_fused)
            .as_micros()
            .min(u64::from(t.lost_timeout_us)) as f32)
            * 1e-6;
        self.last_fused = now;
        self.outliers_in_row = 0;
        let pending = (input.drive_target_nm - input.drive_setpoint_nm) as f32;
        let lookahead_s = t.lookahead_us as f32 * 1e-6;
        let e = input.defocus_now_nm + input.rate_nm_per_s * lookahead_s + pending
            - self.target_defocus_nm as f32;
        if !e.is_finite() {
            return (None, None);
        }
        let previous_error_nm = self.last_error_nm;
        self.last_error_nm = e;
        let max_step = t.max_step_nm as f32;
        self.integral_nm_s += e * dt_s;
        if t.ki_per_s > 0.0 {
            let bound = max_step / t.ki_per_s;
            self.integral_nm_s = self.integral_nm_s.clamp(-bound, bound);
        } else {
            self.integral_nm_s = 0.0;
        }
        let correction = (-(t.kp * e + t.ki_per_s * self.integral_nm_s)).clamp(-max_step, max_step);
        let (lo, hi) = (
            input.min_nm.min(input.max_nm),
            input.max_nm.max(input.min_nm),
        );
        // |correction| <= max_step (a u32), so the conversion is exact.
        let wanted = input.drive_target_nm + libm::roundf(correction) as i64;
        let target = wanted.clamp(lo, hi);
        // NaN sigma: not confident.
        let confident = input.defocus_sigma_nm <= t.lock_tolerance_nm as f32;
        let within = confident && e.abs() <= t.lock_tolerance_nm as f32;
        let out_of_reach = wanted != target && !within;
        if let LockState::Saturated { .. } = self.state {
            if out_of_reach {
                return (Some(target), None);
            }
            // Back within reach: acquire afresh from here.
            self.acquire(now);
        }
        if let LockState::Acquiring {
            since,
            good_frames,
            origin_nm,
            growing_frames,
        } = self.state
        {
            // The first correction of an acquisition knows where the piezo started.
            let origin = origin_nm.unwrap_or(input.drive_target_nm);
            let travel = (target - origin).unsigned_abs();
            if travel > u64::from(t.max_travel_nm) {
                return (None, self.lose(now, LostReason::Travel));
            }
            if out_of_reach {
                return (Some(target), self.saturate(now));
            }
            // Geometric growth (a correction of the wrong sign multiplies the error by
            // 1 + kp): a lagging lock on a fast object grows its error additively, and a
            // sine of 4 um / 3 s tripped a bare "larger than before" on the rig.
            let growing =
                if origin_nm.is_some() && !within && e.abs() > 1.5 * previous_error_nm.abs() {
                    growing_frames.saturating_add(1)
                } else {
                    0
                };
            if growing >= t.lock_frames {
                return (None, self.lose(now, LostReason::Diverging));
            }
            self.state = LockState::Acquiring {
                since,
                good_frames,
                origin_nm: Some(origin),
                growing_frames: growing,
            };
        }
        if out_of_reach {
            return (Some(target), self.saturate(now));
        }
        let change = self.advance(now, within);
        (Some(target), change)
    }

    /// Enters [`LockState::Saturated`] (the integral is dropped: it would only wind up
    /// against the limit).
    fn saturate(&mut self, now: Instant) -> Option<LockChange> {
        self.state = LockState::Saturated { since: now };
        self.integral_nm_s = 0.0;
        Some(LockChange::Saturated)
    }

    fn advance(&mut self, now: Instant, within: bool) -> Option<LockChange> {
        let frames = self.tuning.lock_frames;
        match self.state {
            LockState::Acquiring {
                since,
                good_frames,
                origin_nm,
                growing_frames,
            } => {
                let good = if within {
                    good_frames.saturating_add(1)
                } else {
                    0
                };
                if good >= frames {
                    self.state = LockState::Locked {
                        since: now,
                        bad_frames: 0,
                    };
                    return Some(LockChange::Locked);
                }
                self.state = LockState::Acquiring {
                    since,
                    good_frames: good,
                    origin_nm,
                    growing_frames,
                };
            }
            LockState::Locked { since, bad_frames } => {
                let bad = if within {
                    0
                } else {
                    bad_frames.saturating_add(1)
                };
                self.state = if bad >= frames {
                    LockState::Acquiring {
                        since: now,
                        good_frames: 0,
                        origin_nm: None,
                        growing_frames: 0,
                    }
                } else {
                    LockState::Locked {
                        since,
                        bad_frames: bad,
                    }
                };
            }
            LockState::Idle | LockState::Lost { .. } | LockState::Saturated { .. } => {}
        }
        None
    }

    /// A measurement failed the gate at `now`.
    pub fn on_outlier(&mut self, now: Instant) -> Option<LockChange> {
        if !self.is_active() {
            return None;
        }
        self.outliers_in_row = self.outliers_in_row.saturating_add(1);
        if self.outliers_in_row >= self.tuning.max_outliers {
            return self.lose(now, LostReason::Outliers);
        }
        None
    }

    /// Loses the lock for `reason` if it is active.
    pub fn lose(&mut self, now: Instant, reason: LostReason) -> Option<LockChange> {
        if !self.is_active() {
            return None;
        }
        self.state = LockState::Lost { since: now, reason };
        Some(LockChange::Lost(reason))
    }

    /// Checks the silence timeout.
    pub fn poll(&mut self, now: Instant) -> Option<LockChange> {
        match self.poll_at() {
            Some(deadline) if now >= deadline => self.lose(now, LostReason::Timeout),
            _ => None,
        }
    }

    /// When the silence timeout expires, if active.
    pub fn poll_at(&self) -> Option<Instant> {
        self.is_active().then(|| {
            self.last_fused
                + Duration::from_micros(u64::from(self.tuning.lost_timeout_us))
                + Duration::from_micros(1)
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn at(us: u64) -> Instant {
        Instant::from_micros(us)
    }

    fn input(defocus_now_nm: f32, piezo_nm: i64) -> LockInput {
        LockInput {
            defocus_now_nm,
            rate_nm_per_s: 0.0,
            defocus_sigma_nm: 5.0,
            drive_setpoint_nm: piezo_nm,
            drive_target_nm: piezo_nm,
            min_nm: 0,
            max_nm: 100_000,
        }
    }

    fn tuning() -> LockTuning {
        LockTuning {
            kp: 1.0,
            ki_per_s: 0.0,
            ..default_lock_tuning()
        }
    }

    #[test]
    fn issue20_a_correction_beyond_the_reach_saturates_and_one_within_it_resumes() {
        let mut l = FocusLock::new(tuning());
        l.engage(0, at(0));
        // Locked at 1 um from the lower limit.
        for k in 1..=3 {
            let _ = l.on_fused(at(k * 10_000), input(0.0, 1_000));
        }
        assert_eq!(l.phase().0, LockPhase::Locked);
        // The object 3 um beyond focus: the piezo would have to go to -2 um.
        assert_eq!(
            l.on_fused(at(40_000), input(3_000.0, 1_000)),
            (Some(0), Some(LockChange::Saturated))
        );
        assert_eq!(l.phase(), (LockPhase::Saturated, None));
        assert!(l.is_active() && l.poll_at().is_some());
        // Still beyond: hold at the limit, no news.
        assert_eq!(l.on_fused(at(50_000), input(2_000.0, 0)), (Some(0), None));
        // Back within reach (0.5 um: the piezo goes to 0.5 um): acquiring again.
        let (target, change) = l.on_fused(at(60_000), input(-500.0, 0));
        assert_eq!((target, change), (Some(500), None));
        assert_eq!(l.phase().0, LockPhase::Acquiring);
    }

    #[test]
    fn idle_does_nothing() {
        let mut l = FocusLock::new(tuning());
        assert_eq!(l.on_fused(at(0), input(2_000.0, 50_000)), (None, None));
        assert_eq!(l.poll_at(), None);
        assert_eq!(l.on_outlier(at(0)), None);
    }

    #[test]
    fn acquires_then_locks_after_lock_frames() {
        let mut l = FocusLock::new(tuning());
        l.engage(0, at(0));
        // 2 um beyond focus: move the piezo -2 um at once (kp = 1).
        assert_eq!(
            l.on_fused(at(10_000), input(2_000.0, 50_000)),
            (Some(48_000), None)
        );
        assert_eq!(
            l.on_fused(at(20_000), input(30.0, 48_000)),
            (Some(47_970), None)
        );
        assert_eq!(l.on_fused(at(30_000), input(-20.0, 47_970)).1, None);
        assert_eq!(
            l.on_fused(at(40_000), input(10.0, 47_990)).1,
            Some(LockChange::Locked)
        );
        assert_eq!(l.phase(), (LockPhase::Locked, None));
        // A slew in progress counts: 500 nm still to go makes the error 0.
        let mut pending = input(-500.0, 47_000);
        pending.drive_target_nm = 47_500;
        assert_eq!(l.on_fused(at(50_000), pending), (Some(47_500), None));
    }

    #[test]
    fn corrections_respect_max_step_and_soft_limits() {
        // The piezo jumps between calls here; the travel bound is tested on its own below.
        let mut l = FocusLock::new(LockTuning {
            max_travel_nm: u32::MAX,
            ..tuning()
        });
        l.engage(0, at(0));
        assert_eq!(l.on_fused(at(1), input(9_000.0, 50_000)).0, Some(45_000));
        assert_eq!(l.on_fused(at(2), input(-4_000.0, 98_000)).0, Some(100_000));
        assert_eq!(l.on_fused(at(3), input(4_000.0, 1_000)).0, Some(0));
        assert_eq!(l.on_fused(at(4), input(f32::NAN, 1_000)).0, None);
    }

    #[test]
    fn integral_removes_a_steady_bias() {
        // kp 0.5, ki 20/s: a plant whose defocus is 100 nm + piezo offset; after 200 frames
        // the error is gone.
        let mut l = FocusLock::new(LockTuning {
            kp: 0.5,
            ki_per_s: 20.0,
            ..default_lock_tuning()
        });
        l.engage(0, at(0));
        let mut piezo = 50_000;
        for k in 1..=200u64 {
            let defocus = 100.0 + (piezo - 50_000) as f32;
            piezo = l.on_fused(at(k * 10_000), input(defocus, piezo)).0.unwrap();
        }
        assert!((piezo - 49_900).abs() <= 1, "piezo {piezo}");
    }

    #[test]
    fn silence_and_outliers_lose_the_lock_then_a_measurement_reacquires() {
        let mut l = FocusLock::new(tuning());
        l.engage(0, at(0));
        l.on_fused(at(10_000), input(0.0, 50_000));
        assert_eq!(l.poll_at(), Some(at(260_001)));
        assert_eq!(l.poll(at(260_000)), None);
        assert_eq!(
            l.poll(at(260_001)),
            Some(LockChange::Lost(LostReason::Timeout))
        );
        assert_eq!(l.phase(), (LockPhase::Lost, Some(LostReason::Timeout)));
        assert_eq!(l.poll_at(), None);
        assert!(l.is_engaged() && !l.is_active());
        // Measurements return: acquiring again, and a correction.
        assert_eq!(
            l.on_fused(at(500_000), input(100.0, 50_000)),
            (Some(49_900), None)
        );
        assert_eq!(l.phase().0, LockPhase::Acquiring);
        for k in 1..10u64 {
            assert_eq!(l.on_outlier(at(500_000 + k)), None);
        }
        assert_eq!(
            l.on_outlier(at(600_000)),
            Some(LockChange::Lost(LostReason::Outliers))
        );
        l.release();
        assert_eq!(l.phase(), (LockPhase::Idle, None));
    }

    #[test]
    fn tuning_ranges_are_checked() {
        let bad = |f: fn(&mut LockTuning)| {
            let mut t = default_lock_tuning();
            f(&mut t);
            validate_lock_tuning(&t)
        };
        assert_eq!(bad(|t| t.kp = 0.0), Err(TuningField::Kp));
        assert_eq!(bad(|t| t.kp = 1.6), Err(TuningField::Kp));
        assert_eq!(bad(|t| t.ki_per_s = f32::NAN), Err(TuningField::Ki));
        assert_eq!(bad(|t| t.lock_frames = 0), Err(TuningField::LockFrames));
        assert_eq!(
            bad(|t| t.lost_timeout_us = 0),
            Err(TuningField::LostTimeout)
        );
        assert_eq!(bad(|t| t.max_outliers = 0), Err(TuningField::MaxOutliers));
        assert_eq!(bad(|t| t.max_step_nm = 0), Err(TuningField::MaxStep));
        assert_eq!(
            bad(|t| t.max_travel_nm = 4_999),
            Err(TuningField::MaxTravel)
        );
        assert_eq!(bad(|_| {}), Ok(()));
    }

    /// Runs the default lock on a plant at 50 frames/s whose estimated defocus is
    /// `estimate(piezo_nm)`; returns the piezo targets and the first loss (frame, reason).
    fn run_plant(
        estimate: impl Fn(i64) -> f32,
        frames: u64,
    ) -> (FocusLock, Vec<i64>, Option<(u64, LostReason)>) {
        let mut l = FocusLock::new(default_lock_tuning());
        l.engage(0, at(0));
        let mut piezo = 50_000;
        let mut targets = Vec::new();
        let mut lost = None;
        for k in 1..=frames {
            let (target, change) = l.on_fused(at(k * 20_000), input(estimate(piezo), piezo));
            if let Some(t) = target {
                piezo = t;
                targets.push(t);
            }
            if let (Some(LockChange::Lost(why)), None) = (change, lost) {
                lost = Some((k, why));
            }
        }
        (l, targets, lost)
    }

    #[test]
    fn issue16_an_estimate_in_focus_but_uncertain_never_locks() {
        // Far outside the calibration the GPR says about 0 um with a sigma of microns: an
        // estimate "in focus" that the filter does not believe. The lock neither locks on
        // it nor counts it within tolerance; once the sigma is below the tolerance, the
        // same estimate locks in lock_frames frames.
        let mut l = FocusLock::new(tuning());
        l.engage(0, at(0));
        let frames = u64::from(default_lock_tuning().lock_frames);
        for (k, sigma) in (1..=3 * frames).zip([2_000.0, 150.0, 101.0, f32::NAN].iter().cycle()) {
            let (_, change) = l.on_fused(
                at(k * 20_000),
                LockInput {
                    defocus_sigma_nm: *sigma,
                    ..input(0.0, 50_000)
                },
            );
            assert_eq!(change, None, "frame {k}");
            assert_eq!(l.phase().0, LockPhase::Acquiring, "frame {k}");
        }
        let mut locked_at = None;
        for k in 1..=frames {
            let (_, change) = l.on_fused(at((3 * frames + k) * 20_000), input(0.0, 50_000));
            if change == Some(LockChange::Locked) {
                locked_at = Some(k);
            }
        }
        assert_eq!(locked_at, Some(frames));
        // Locked, an estimate that turns uncertain counts as outside: lock_frames of them
        // and the lock is acquiring again.
        for k in 1..=frames {
            l.on_fused(
                at((4 * frames + k) * 20_000),
                LockInput {
                    defocus_sigma_nm: 500.0,
                    ..input(0.0, 50_000)
                },
            );
        }
        assert_eq!(l.phase().0, LockPhase::Acquiring);
    }

    #[test]
    fn issue16_acquisition_from_three_um_either_side_locks_within_the_travel_budget() {
        for start_nm in [3_000.0f32, -3_000.0] {
            // A true plant: moving the piezo by +d moves the defocus by +d.
            let (l, targets, lost) = run_plant(|piezo| start_nm + (piezo - 50_000) as f32, 20);
            assert_eq!(lost, None, "start {start_nm}");
            assert_eq!(l.phase(), (LockPhase::Locked, None), "start {start_nm}");
            let last = *targets.last().unwrap();
            // Locked: within the 100 nm tolerance of the piezo that cancels the defocus.
            assert!(
                (last - (50_000 - start_nm as i64)).abs() <= 100,
                "piezo {last}"
            );
        }
    }

    #[test]
    fn issue16_a_stuck_estimate_stops_the_runaway_at_the_travel_bound_and_holds() {
        // The estimator says +500 nm wherever the piezo goes (outside its calibration): the
        // lock keeps stepping the piezo down. Without the bound it reaches the soft limit.
        let (mut l, targets, lost) = run_plant(|_| 500.0, 200);
        let (frame, why) = lost.expect("the runaway was not stopped");
        assert_eq!(why, LostReason::Travel);
        assert_eq!(l.phase(), (LockPhase::Lost, Some(LostReason::Travel)));
        // Every target it sent is within the budget; the one that would exceed it is not sent.
        let worst = targets.iter().map(|t| (t - 50_000).abs()).max().unwrap();
        assert!(worst <= 10_000, "travelled {worst} nm");
        assert!(worst > 9_000, "stopped early, after {worst} nm");
        assert_eq!(frame, targets.len() as u64 + 1);
        // More measurements do not restart it: the host has to engage again.
        assert_eq!(
            l.on_fused(at(10_000_000), input(500.0, 40_000)),
            (None, None)
        );
        assert_eq!(l.poll_at(), None);
        l.engage(0, at(10_000_001));
        assert_eq!(l.phase().0, LockPhase::Acquiring);
        assert_eq!(
            l.on_fused(at(10_020_000), input(500.0, 40_000)).0,
            // kp 1.2 of the 500 nm error and 20 nm of integral (ki 2/s over 20 ms).
            Some(39_380)
        );
    }

    #[test]
    fn issue16_an_error_that_grows_under_correction_is_diverging() {
        // The plant's sign is wrong: +d of piezo moves the defocus by -d, so every correction
        // makes the error larger (0.2 um off: 0.36, 0.65, 1.17 um...).
        let (l, targets, lost) = run_plant(|piezo| 200.0 - (piezo - 50_000) as f32, 50);
        assert_eq!(lost, Some((4, LostReason::Diverging)));
        assert_eq!(targets.len(), 3);
        assert_eq!(l.phase(), (LockPhase::Lost, Some(LostReason::Diverging)));
        // A converging acquisition from the same error never counts as growing.
        let (_, _, lost) = run_plant(|piezo| 200.0 + (piezo - 50_000) as f32, 50);
        assert_eq!(lost, None);
    }

    #[test]
    fn issue16_after_locking_the_piezo_follows_a_long_drift() {
        // 2 um/s for 10 s: 20 um of travel, twice the acquisition budget, and no loss.
        let mut l = FocusLock::new(default_lock_tuning());
        l.engage(0, at(0));
        let mut piezo = 50_000;
        for k in 1..=500u64 {
            let object_nm = 40.0 * k as f32;
            let defocus = object_nm + (piezo - 50_000) as f32;
            let mut i = input(defocus, piezo);
            i.rate_nm_per_s = 2_000.0;
            let (target, change) = l.on_fused(at(k * 20_000), i);
            assert!(!matches!(change, Some(LockChange::Lost(_))), "frame {k}");
            piezo = target.unwrap();
        }
        assert_eq!(l.phase().0, LockPhase::Locked);
        assert!((piezo - 30_000).abs() < 100, "piezo {piezo}");
    }
}
