//! The depth filter and the focus lock run in the host (issue 22), for a rig with no zfocus
//! controller: the piezo is a vendor controller's ([`crate::vendor`]).
//!
//! This is the firmware's own code, not a second implementation: [`DepthFusion`] (paper 1's
//! Kalman filter, eqs. 10-11, with the gate, the manoeuvre compensation and re-acquisition),
//! [`FocusLock`] (the PI lock with its acquisition, travel budget and divergence checks) and
//! [`StageHistory`] (the piezo's path, so that a measurement taken while the piezo moved is
//! corrected for that motion), driven here as `zfocus_firmware::Controller` drives them:
//! each measurement is fused, an engaged lock then computes a piezo target, and the target
//! is sent to the vendor controller as an absolute move. The difference is where time and
//! the piezo come from: time is the host's clock, and the piezo's path is the targets the
//! host commanded (a PI controller's servo follows a target within about a millisecond).
//!
//! A lost lock holds the piezo (`HLT`) and forgets the estimate, as on the controller.

use zfocus_firmware::{
    default_filter_tuning, default_lock_tuning, focus_state_of, DepthFusion, FocusLock,
    FrameMeasurement, Instant, LockChange, LockInput, StageHistory, STAGE_HISTORY_KNOTS,
};
use zfocus_protocol::{
    FilterTuning, FocusState, LockTuning, LostReason, MeasurementKind, Rejection,
};

use crate::stage::{Stage, StageError};
use crate::{Axis, AxisSelect};

/// The filter, the lock and the piezo's path, in the host.
#[derive(Debug, Clone)]
pub struct HostLoop {
    fusion: DepthFusion,
    lock: FocusLock,
    history: StageHistory<STAGE_HISTORY_KNOTS>,
    /// The piezo's soft limits, nm (the lock's reach).
    reach_nm: (i64, i64),
    /// The piezo target last commanded, nm.
    target_nm: Option<i64>,
    /// Lock transitions not yet read by [`HostLoop::take_changes`].
    changes: Vec<LockChange>,
}

fn nm(um: f64) -> i64 {
    (um * 1000.0)
        .round()
        .clamp(i64::MIN as f64, i64::MAX as f64) as i64
}

impl HostLoop {
    /// A loop with the controller's default tuning, for a piezo of `limits_um`.
    pub fn new(limits_um: (f64, f64)) -> HostLoop {
        HostLoop::with_tuning(limits_um, default_filter_tuning(), default_lock_tuning())
    }

    /// The same with `filter` and `lock` tuning (invalid tuning falls back to the defaults,
    /// as on the controller).
    pub fn with_tuning(limits_um: (f64, f64), filter: FilterTuning, lock: LockTuning) -> Self {
        let (lo, hi) = (nm(limits_um.0), nm(limits_um.1));
        HostLoop {
            fusion: DepthFusion::new(filter),
            lock: FocusLock::new(lock),
            history: StageHistory::default(),
            reach_nm: (lo.min(hi), hi.max(lo)),
            target_nm: None,
            changes: Vec::new(),
        }
    }

    /// Records where the piezo is commanded to be at `now` (also after moves made by others,
    /// e.g. an autofocus search between measurements).
    pub fn observe(&mut self, now: Instant, piezo_um: f64) {
        let p = nm(piezo_um);
        self.target_nm = Some(p);
        self.history.observe(
            now,
            i32::try_from(p).unwrap_or(if p < 0 { i32::MIN } else { i32::MAX }),
        );
    }

    /// Engages the lock at `target_um` of defocus.
    pub fn engage(&mut self, target_um: f64, now: Instant) {
        let t = nm(target_um).clamp(i64::from(i32::MIN), i64::from(i32::MAX));
        self.lock.engage(i32::try_from(t).unwrap_or(0), now);
    }

    /// Releases the lock; the piezo holds where it is.
    pub fn release(&mut self) {
        self.lock.release();
    }

    /// Whether the lock is engaged.
    pub fn is_engaged(&self) -> bool {
        self.lock.is_engaged()
    }

    /// Fuses one depth measurement of `kind` (an absolute defocus, or its change since an
    /// earlier frame: paper 1's eq. 11, both rows) of a frame exposed at `frame_time`; an
    /// engaged lock then moves the piezo through `piezo`. The inner result is the filter's
    /// verdict on the measurement; the outer one the piezo's. `clock` reads the host's time
    /// (the time base of `frame_time`).
    pub fn measure(
        &mut self,
        piezo: &mut dyn Stage,
        clock: &dyn Fn() -> Instant,
        frame_time: Instant,
        kind: MeasurementKind,
        value_um: f64,
        sigma_um: f64,
    ) -> Result<Result<(), Rejection>, StageError> {
        let now = clock();
        self.poll(piezo, now)?;
        let m = FrameMeasurement {
            frame_time,
            kind,
            value_nm: (value_um * 1000.0) as f32,
            variance_nm2: (sigma_um * 1000.0).powi(2) as f32,
        };
        match self.fusion.fuse(&m, &self.history, now) {
            Ok(()) => {}
            Err(Rejection::Outlier) => {
                if let Some(change) = self.lock.on_outlier(now) {
                    self.changed(piezo, change)?;
                }
                return Ok(Err(Rejection::Outlier));
            }
            Err(why) => return Ok(Err(why)),
        }
        if !self.lock.is_engaged() {
            return Ok(Ok(()));
        }
        let (Some(defocus_now_nm), Some(here)) =
            (self.fusion.defocus_at(now, &self.history), self.target_nm)
        else {
            return Ok(Ok(()));
        };
        let input = LockInput {
            defocus_now_nm,
            rate_nm_per_s: self.fusion.filter().state()[1],
            defocus_sigma_nm: self.fusion.filter().covariance()[0][0].max(0.0).sqrt(),
            drive_setpoint_nm: here,
            drive_target_nm: here,
            min_nm: self.reach_nm.0,
            max_nm: self.reach_nm.1,
        };
        let (target, change) = self.lock.on_fused(now, input);
        if let Some(change) = change {
            self.changed(piezo, change)?;
        }
        if let Some(target) = target {
            let target = target.clamp(self.reach_nm.0, self.reach_nm.1);
            if Some(target) != self.target_nm {
                // The piezo held its last target until now: a knot here, so that the path
                // steps at the move instead of ramping over the whole frame.
                self.observe(clock(), here as f64 / 1000.0);
                match piezo.move_to(Axis::Piezo, target as f64 / 1000.0) {
                    // The path's knot when the device has taken the target: the move's
                    // bytes and its error check have passed by the time move_to returns.
                    Ok(()) => self.observe(clock(), target as f64 / 1000.0),
                    Err(e) => {
                        if let Some(change) = self.lock.lose(now, LostReason::PiezoFault) {
                            self.changes.push(change);
                            self.fusion.reset();
                        }
                        return Err(e);
                    }
                }
            }
        }
        Ok(Ok(()))
    }

    /// Checks the lock's silence timeout at `now`.
    pub fn poll(&mut self, piezo: &mut dyn Stage, now: Instant) -> Result<(), StageError> {
        match self.lock.poll(now) {
            Some(change) => self.changed(piezo, change),
            None => Ok(()),
        }
    }

    fn changed(&mut self, piezo: &mut dyn Stage, change: LockChange) -> Result<(), StageError> {
        self.changes.push(change);
        if let LockChange::Lost(_) = change {
            // Hold where it is and forget the estimate, as the controller does.
            self.fusion.reset();
            piezo.stop(AxisSelect::One(Axis::Piezo))?;
        }
        Ok(())
    }

    /// The lock's transitions since the last call, oldest first.
    pub fn take_changes(&mut self) -> Vec<LockChange> {
        std::mem::take(&mut self.changes)
    }

    /// The filter's estimate and the lock's phase at `now`, as a controller reports them.
    pub fn focus_state(&self, now: Instant) -> FocusState {
        focus_state_of(&self.fusion, &self.lock, &self.history, now, 0)
    }
}
