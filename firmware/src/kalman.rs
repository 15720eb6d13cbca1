//! The depth Kalman filter: state `[defocus, rate]`, scalar measurements, Joseph-form update.
//! (One filter over nalgebra matrices for any state model; see the end of these docs.)
//!
//! This is paper 1's filter (eqs. 10-11), generalised to irregular frame times and to a
//! moving stage. The state is `x = [d, v]`: `d` the defocus (nm, object minus focal plane,
//! stage motion included) and `v` the rate of the object's *own* defocus change (nm/s, stage
//! motion excluded). One step over `dt` seconds with a known stage displacement `u` nm is
//!
//! ```text
//! x(t) = F x(t-dt) + B u + w,   F = [[1, dt], [0, 1]],   B = [1, 0]^T          (eq. 10)
//! Q = q [[dt^3/3, dt^2/2], [dt^2/2, dt]]   (white acceleration of spectral density q)
//! ```
//!
//! and each measurement is scalar, `z = h x + e`, `e ~ N(0, r)` with its own `r`:
//! an absolute defocus has `h = [1, 0]` (eq. 11, first row: `z_d`), a defocus increment
//! over `span` seconds has `h = [0, span]` (eq. 11, second row: `z_g(t+1) - z_g(t)`).
//! Paper 1's model, `A = [[1, 1], [0, 1]]` and `[z_d, dz_g] = I x + noise`, is the case
//! `dt = span = 1` with both rows fused at the same time stamp: two sequential scalar
//! updates with independent noise equal the joint update with `H = I` and diagonal `R`
//! (checked against a joint-update reference in `tests/kalman_reference.rs`).
//!
//! Two additions keep the gate from locking the filter out (issue 16). A constant-velocity
//! prediction overshoots a turning point; the Mahalanobis gate then rejects the correct
//! measurements and, with nothing fused, the prediction runs on. So:
//!
//! - **Manoeuvre compensation** (Bar-Shalom, Li and Kirubarajan, *Estimation with
//!   Applications to Tracking and Navigation*, 2001, ch. 11.2, adjustable-level process
//!   noise, here with a one-step window): a measurement whose normalised innovation squared
//!   `residual^2 / S` exceeds `manoeuvre_nis` is fused with the step's process noise `Q`
//!   multiplied by `manoeuvre_noise_factor` (the prediction's `P` plus `(factor - 1) Q`),
//!   if the gate passes it then; the rate follows the turn within a frame or two.
//! - **Re-acquisition** after `reacquire_after` consecutive absolute measurements beyond the
//!   gate whose residuals agree in sign (a manoeuvre the noise boost could not follow,
//!   not scattered outliers): the filter restarts from the last two of them by two-point
//!   differencing (ibid., ch. 5.5.3): `x = [z2, (z2 - z1) / dt]`,
//!   `P = [[r2, r2 / dt], [r2 / dt, (r1 + r2) / dt^2]]`, and counts a re-acquisition.
//!   An isolated outlier is still rejected and leaves the state as the prediction.
//!
//! The equations are written once, for any number of states, on nalgebra's fixed-size
//! matrices (`SMatrix`, `SVector`; no heap, no std): [`Kalman`] is the filter over a
//! [`StateModel`], which says `F`, `Q`, `B`, the measurement rows and how to start, and
//! [`KalmanFilter`] is the instance the controller runs, [`Kalman`] over
//! [`ConstantVelocity`] (the model above). Issue 20 moved the filter onto nalgebra; the
//! hand-written 2x2 filter it replaced is kept as `tests/reference/kalman_v1.rs`, which
//! `tests/kalman_replay.rs` replays against it.
//!
//! This module owns the numbers only: no time stamps, no stage, no link (see `fusion.rs`).

use core::marker::PhantomData;

use nalgebra::{SMatrix, SVector};
use zfocus_protocol::{FilterTuning, Rejection, TuningField};

/// The filter tuning the controller boots with.
///
/// Issue 16 re-chose `q` with manoeuvre compensation and re-acquisition on, by replaying the
/// rig's GPR depths (platform-a, 4-feature GPR, 30 s at 50 frames/s; sines 2 um / 3 s and
/// 5 s, 1 um / 2 s, 2.5 um / 10 s, triangles 2 um / 3 s and 5 s, 2.5 um / 3 s and 5 s,
/// 1 um / 2 s, random walks of 0.02 and 0.05 um per frame) through this filter's equations.
/// Worst fused / raw RMSE over the family, and over the sines and triangles of period at
/// least 3 s: `q = 1e6` alone 3.46 / 1.75 (lock-outs of 91 frames without re-acquisition);
/// `1e7` alone 2.21 / 1.44; `3e7` alone 1.68 / 1.00; `1e6` with compensation (NIS > 9,
/// x1000) 1.93 / 1.14; `3e6` (NIS > 9, x1000) 1.78 / 0.77; `1e7` (NIS > 4, x100) 1.36 /
/// 0.79, chosen: the lowest worst case of all, within 0.02 of the best on the long periods.
/// The random walks stay above 1: a frame's motion there is larger than its noise, and a
/// constant-velocity model extrapolates a rate that does not exist.
///
/// The issue-5 figures below are for `q` alone.
///
/// `q = 1e6 nm^2/s^3`, a compromise between the two motions of issue 5. For the lock's
/// 1 um/s drift plus a 0.5 um, 0.2 Hz sine at 100 frames/s with 50 nm noise, a numpy sweep
/// over `1e4..1e7` gave 16 nm RMS at `1e5`, 19 nm at `1e6`, 28 nm at `1e4`. For paper 1's
/// tracking experiment (a 2 um, 5 s sine at 50 frames/s, 50-100 nm noise; host
/// `fusion` tests) the fused/raw RMSE ratio is 1.01 at `1e5`, 0.51-0.56 at `1e6`-`3e6` and
/// 0.66-0.75 at `1e8`: `1e5` lags that sine by as much as the noise. Faster objects need a
/// larger `q` (`SetFilterTuning`, `zfocus fuse --process-noise`).
pub const fn default_filter_tuning() -> FilterTuning {
    FilterTuning {
        process_noise_nm2_per_s3: 1.0e7,
        gate_sigma: 5.0,
        // (20 um/s)^2: no rate is known when the filter starts.
        initial_rate_variance_nm2_per_s2: 4.0e8,
        manoeuvre_nis: 4.0,
        manoeuvre_noise_factor: 100.0,
        // The shortest run that is not a single outlier: lock-outs of 2 frames at most.
        reacquire_after: 2,
        imm: None,
    }
}

/// Checks every field of `t` is finite and > 0; names the first that is not.
pub fn validate_filter_tuning(t: &FilterTuning) -> Result<(), TuningField> {
    let positive = |v: f32| v.is_finite() && v > 0.0;
    if !positive(t.process_noise_nm2_per_s3) {
        return Err(TuningField::ProcessNoise);
    }
    if !positive(t.gate_sigma) {
        return Err(TuningField::GateSigma);
    }
    if !positive(t.initial_rate_variance_nm2_per_s2) {
        return Err(TuningField::InitialRateVariance);
    }
    if !positive(t.manoeuvre_nis) {
        return Err(TuningField::ManoeuvreNis);
    }
    if !(t.manoeuvre_noise_factor.is_finite() && t.manoeuvre_noise_factor >= 1.0) {
        return Err(TuningField::ManoeuvreNoiseFactor);
    }
    if t.reacquire_after == 1 {
        return Err(TuningField::ReacquireAfter);
    }
    if let Some(imm) = &t.imm {
        if !positive(imm.jerk_noise_nm2_per_s5) {
            return Err(TuningField::ImmJerkNoise);
        }
        if !positive(imm.velocity_noise_nm2_per_s3) {
            return Err(TuningField::ImmVelocityNoise);
        }
        if !positive(imm.walk_noise_nm2_per_s) {
            return Err(TuningField::ImmWalkNoise);
        }
        let p = imm.stay_probability;
        if !(p.is_finite() && p > 1.0 / 3.0 && p < 1.0) {
            return Err(TuningField::ImmStayProbability);
        }
    }
    Ok(())
}

/// Counters of what the filter did with its measurements.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct FilterStats {
    /// Measurements fused (the one that started the filter included).
    pub accepted: u32,
    /// Measurements beyond the Mahalanobis gate.
    pub outliers: u32,
    /// Measurements rejected for any other reason.
    pub invalid: u32,
    /// Restarts from the measurements after a run of gate rejections (the measurement that
    /// restarted the filter is counted here and as accepted, not as an outlier).
    pub reacquisitions: u32,
    /// Measurements fused with manoeuvre compensation (boosted process noise).
    pub manoeuvres: u32,
}

impl FilterStats {
    /// Counts a restart from a run of rejections: the rejection just counted is a
    /// re-acquisition, not an outlier, and its measurement is accepted. Returns the
    /// innovation the restart reports (none: the state is the measurement).
    pub(crate) fn reacquired(&mut self, r_nm2: f32) -> Innovation {
        self.outliers = self.outliers.saturating_sub(1);
        self.accepted = self.accepted.saturating_add(1);
        self.reacquisitions = self.reacquisitions.saturating_add(1);
        Innovation {
            residual: 0.0,
            variance: r_nm2,
            distance2: 0.0,
        }
    }
}

/// A linear state model of the depth filter: what the `N` states are, how they move over
/// `dt` seconds (eq. 10: `x(t) = F x(t - dt) + B u + w`, `w ~ N(0, Q)`), which state rows
/// the two kinds of measurement see (eq. 11), and how the filter starts from measurements.
///
/// The filter ([`Kalman`]) owns the gate, the Joseph-form update, manoeuvre compensation and
/// re-acquisition; a model owns only these matrices, so a third state (an acceleration) or
/// another measurement row is a new model, not a new filter.
pub trait StateModel<const N: usize> {
    /// `F(dt)`, the state transition over `dt_s` seconds (`dt_s >= 0`, finite).
    fn transition(dt_s: f32) -> SMatrix<f32, N, N>;
    /// `Q(dt)`, the process noise over `dt_s` seconds for the tuning's spectral density `q`.
    fn process_noise(q: f32, dt_s: f32) -> SMatrix<f32, N, N>;
    /// `B`, the state's response to a known stage displacement of 1 nm.
    fn control() -> SVector<f32, N>;
    /// The predicted covariance `F P F^T + Q` over `dt_s` seconds, `F = transition(dt_s)`.
    /// Provided as nalgebra multiplies it; a model may evaluate its own closed form
    /// (`tests/kalman_replay.rs` does, to show the rest of the filter's arithmetic is the
    /// hand-written filter's, bit for bit).
    fn predict_covariance(
        p: &SMatrix<f32, N, N>,
        q: &SMatrix<f32, N, N>,
        dt_s: f32,
    ) -> SMatrix<f32, N, N> {
        let f = Self::transition(dt_s);
        f * p * f.transpose() + q
    }
    /// `h` of an absolute defocus measurement (eq. 11, first row).
    fn absolute_row() -> SVector<f32, N>;
    /// `h` of a defocus increment over `span_s` seconds (eq. 11, second row).
    fn increment_row(span_s: f32) -> SVector<f32, N>;
    /// The state and covariance after one absolute measurement `z` of variance `r`.
    fn start(z: f32, r: f32, tuning: &FilterTuning) -> (SVector<f32, N>, SMatrix<f32, N, N>);
    /// The state and covariance from two absolute measurements `dt_s` apart (re-acquisition):
    /// `(z1, r1)` the earlier, `(z2, r2)` the later.
    fn restart(
        earlier: (f32, f32),
        later: (f32, f32),
        dt_s: f32,
        tuning: &FilterTuning,
    ) -> (SVector<f32, N>, SMatrix<f32, N, N>);
}

/// Paper 1's model, `x = [defocus nm, rate nm/s]`: constant velocity driven by white
/// acceleration (see the module docs for `F`, `Q`, `B` and the measurement rows).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ConstantVelocity;

impl StateModel<2> for ConstantVelocity {
    fn transition(dt_s: f32) -> SMatrix<f32, 2, 2> {
        SMatrix::<f32, 2, 2>::new(1.0, dt_s, 0.0, 1.0)
    }

    fn process_noise(q: f32, dt_s: f32) -> SMatrix<f32, 2, 2> {
        let dt2 = dt_s * dt_s;
        let (q00, q01, q11) = (q * dt2 * dt_s / 3.0, q * dt2 / 2.0, q * dt_s);
        SMatrix::<f32, 2, 2>::new(q00, q01, q01, q11)
    }

    fn control() -> SVector<f32, 2> {
        SVector::<f32, 2>::new(1.0, 0.0)
    }

    fn absolute_row() -> SVector<f32, 2> {
        SVector::<f32, 2>::new(1.0, 0.0)
    }

    fn increment_row(span_s: f32) -> SVector<f32, 2> {
        SVector::<f32, 2>::new(0.0, span_s)
    }

    fn start(z: f32, r: f32, tuning: &FilterTuning) -> (SVector<f32, 2>, SMatrix<f32, 2, 2>) {
        (
            SVector::<f32, 2>::new(z, 0.0),
            SMatrix::<f32, 2, 2>::new(r, 0.0, 0.0, tuning.initial_rate_variance_nm2_per_s2),
        )
    }

    /// Two-point differencing (Bar-Shalom et al., ch. 5.5.3): `x = [z2, (z2 - z1) / dt]`,
    /// `P = [[r2, r2 / dt], [r2 / dt, (r1 + r2) / dt^2]]`; with no time between them, the
    /// later measurement alone as [`StateModel::start`] takes it.
    fn restart(
        (z1, r1): (f32, f32),
        (z2, r2): (f32, f32),
        dt_s: f32,
        tuning: &FilterTuning,
    ) -> (SVector<f32, 2>, SMatrix<f32, 2, 2>) {
        if dt_s.is_nan() || dt_s <= 0.0 {
            return Self::start(z2, r2, tuning);
        }
        let p01 = r2 / dt_s;
        (
            SVector::<f32, 2>::new(z2, (z2 - z1) / dt_s),
            SMatrix::<f32, 2, 2>::new(r2, p01, p01, (r1 + r2) / (dt_s * dt_s)),
        )
    }
}

/// The run of consecutive absolute measurements beyond the gate.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct RejectedRun {
    /// Rejections in a row.
    pub(crate) count: u8,
    /// The last rejected value and its variance, nm and nm^2.
    pub(crate) z_nm: f32,
    pub(crate) r_nm2: f32,
    /// Sign of the residuals of the run (+1 or -1).
    pub(crate) sign: f32,
    /// Seconds predicted since the last rejected measurement.
    pub(crate) since_s: f32,
}

impl RejectedRun {
    /// The run after one more gate rejection of `z_nm` (variance `r_nm2`, residual positive
    /// if `above`): counted on from `prev` if the signs agree, else a new run. `Ok`: keep
    /// waiting, with this measurement as the run's last. `Err`: the `reacquire_after`-th
    /// agreeing rejection (0 never), a restart from the run's last measurement (still the
    /// earlier one, `since_s` before) and this one.
    pub(crate) fn next(
        prev: Option<Self>,
        z_nm: f32,
        r_nm2: f32,
        above: bool,
        reacquire_after: u8,
    ) -> Result<Self, Self> {
        let sign = if above { 1.0 } else { -1.0 };
        let run = match prev {
            Some(run) if run.sign == sign => RejectedRun {
                count: run.count.saturating_add(1),
                ..run
            },
            _ => RejectedRun {
                count: 1,
                z_nm,
                r_nm2,
                sign,
                since_s: 0.0,
            },
        };
        if reacquire_after == 0 || run.count < reacquire_after {
            return Ok(RejectedRun {
                z_nm,
                r_nm2,
                since_s: 0.0,
                ..run
            });
        }
        Err(run)
    }

    /// [`RejectedRun::next`] on the filter's present run in `slot`: `None` while the run
    /// keeps waiting (`slot` holds it, with this measurement as its last); `Some(run)`
    /// when the run is due for a restart (`slot` left as it was, for the caller to clear).
    pub(crate) fn advance(
        slot: &mut Option<Self>,
        z_nm: f32,
        r_nm2: f32,
        above: bool,
        reacquire_after: u8,
    ) -> Option<Self> {
        match Self::next(*slot, z_nm, r_nm2, above, reacquire_after) {
            Ok(waiting) => {
                *slot = Some(waiting);
                None
            }
            Err(due) => Some(due),
        }
    }

    /// Seconds between the run's earlier measurement and the latest (0 for a run of one).
    pub(crate) fn span_s(&self) -> f32 {
        if self.count >= 2 {
            self.since_s
        } else {
            0.0
        }
    }
}

/// The result of fusing one measurement.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Innovation {
    /// Measurement minus prediction, in the measurement's unit.
    pub residual: f32,
    /// Innovation variance `S = h P h^T + r`.
    pub variance: f32,
    /// Squared Mahalanobis distance `residual^2 / S`.
    pub distance2: f32,
}

/// The depth Kalman filter over a [`StateModel`] of `N` states (f32, fixed-size nalgebra
/// matrices, no heap).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Kalman<const N: usize, M> {
    tuning: FilterTuning,
    /// The state, in the model's units.
    x: SVector<f32, N>,
    /// Its covariance, kept exactly symmetric.
    p: SMatrix<f32, N, N>,
    started: bool,
    stats: FilterStats,
    /// The process noise `Q` the last prediction added (manoeuvre compensation adds a
    /// multiple of it); zero once a measurement has used it.
    q_step: SMatrix<f32, N, N>,
    /// The present run of gate rejections, if any.
    rejected: Option<RejectedRun>,
    model: PhantomData<M>,
}

/// The filter the controller runs: paper 1's `[defocus nm, rate nm/s]` model.
pub type KalmanFilter = Kalman<2, ConstantVelocity>;

impl<const N: usize, M: StateModel<N>> Kalman<N, M> {
    /// A filter that has not started; invalid tuning falls back to [`default_filter_tuning`].
    pub fn new(tuning: FilterTuning) -> Self {
        let tuning = match validate_filter_tuning(&tuning) {
            Ok(()) => tuning,
            Err(_) => default_filter_tuning(),
        };
        Kalman {
            tuning,
            x: SVector::zeros(),
            p: SMatrix::zeros(),
            started: false,
            stats: FilterStats::default(),
            q_step: SMatrix::zeros(),
            rejected: None,
            model: PhantomData,
        }
    }

    /// The tuning in use.
    pub fn tuning(&self) -> FilterTuning {
        self.tuning
    }

    /// Forgets the estimate (the next [`Kalman::start`] begins afresh); keeps the counters.
    pub fn reset(&mut self) {
        self.started = false;
        self.x = SVector::zeros();
        self.p = SMatrix::zeros();
        self.q_step = SMatrix::zeros();
        self.rejected = None;
    }

    /// Whether an absolute measurement has started the filter.
    pub fn is_started(&self) -> bool {
        self.started
    }

    /// The state; for [`KalmanFilter`], `[defocus nm, rate nm/s]`.
    pub fn state(&self) -> [f32; N] {
        self.x.into()
    }

    /// The covariance as rows (it is symmetric); for [`KalmanFilter`],
    /// `[[P00, P01], [P01, P11]]` in nm^2, nm^2/s, nm^2/s^2.
    pub fn covariance(&self) -> [[f32; N]; N] {
        self.p.transpose().into()
    }

    /// The counters.
    pub fn stats(&self) -> FilterStats {
        self.stats
    }

    /// Puts back counters saved before a retune.
    pub(crate) fn restore_stats(&mut self, stats: FilterStats) {
        self.stats = stats;
    }

    /// Counts a rejection decided outside the filter (time stamps, stage history) and returns it.
    pub fn count_rejection(&mut self, why: Rejection) -> Rejection {
        match why {
            Rejection::Outlier => self.stats.outliers = self.stats.outliers.saturating_add(1),
            _ => self.stats.invalid = self.stats.invalid.saturating_add(1),
        }
        why
    }

    /// Starts the filter from an absolute defocus `z_nm` of variance `r_nm2`, as the model
    /// says ([`ConstantVelocity`]: `x = [z, 0]`, `P = diag(r, initial rate variance)`).
    /// Not gated.
    pub fn start(&mut self, z_nm: f32, r_nm2: f32) -> Result<(), Rejection> {
        check_measurement(z_nm, r_nm2).map_err(|why| self.count_rejection(why))?;
        (self.x, self.p) = M::start(z_nm, r_nm2, &self.tuning);
        self.started = true;
        self.q_step = SMatrix::zeros();
        self.rejected = None;
        self.stats.accepted = self.stats.accepted.saturating_add(1);
        Ok(())
    }

    /// Eq. 10: `x = F x + B u`, `P = F P F^T + Q` over `dt_s` seconds with the stage
    /// displacement `stage_delta_nm` as the known input `u`. A negative or non-finite `dt_s`
    /// counts as 0; a non-finite displacement as none. If the covariance overflows, the
    /// filter resets.
    pub fn predict(&mut self, dt_s: f32, stage_delta_nm: f32) {
        let dt = if dt_s.is_finite() && dt_s > 0.0 {
            dt_s
        } else {
            0.0
        };
        let u = if stage_delta_nm.is_finite() {
            stage_delta_nm
        } else {
            0.0
        };
        self.x = M::transition(dt) * self.x + M::control() * u;
        self.q_step = M::process_noise(self.tuning.process_noise_nm2_per_s3, dt);
        self.p = symmetric(M::predict_covariance(&self.p, &self.q_step, dt));
        if let Some(run) = self.rejected.as_mut() {
            run.since_s += dt;
        }
        if !(self.x.iter().chain(self.p.iter()).all(|v| v.is_finite())) {
            self.reset();
            return;
        }
        // A nearly singular P (a tiny defocus variance next to a large rate variance)
        // propagates to a determinant that f32 rounding can push below zero.
        self.p = keep_positive_definite(self.p);
    }

    /// Eq. 11, first row: fuses an absolute defocus `z_nm` of variance `r_nm2`. The
    /// `reacquire_after`-th gate rejection in a row (residuals of one sign) restarts the
    /// filter from the last two rejected values instead (see the module docs).
    pub fn update_absolute(&mut self, z_nm: f32, r_nm2: f32) -> Result<Innovation, Rejection> {
        let h = M::absolute_row();
        let predicted = h.dot(&self.x);
        let result = self.update(h, z_nm, r_nm2);
        if result != Err(Rejection::Outlier) {
            self.rejected = None;
            return result;
        }
        let Some(run) = RejectedRun::advance(
            &mut self.rejected,
            z_nm,
            r_nm2,
            z_nm >= predicted,
            self.tuning.reacquire_after,
        ) else {
            return result;
        };
        // Re-acquire from the last two rejected measurements (one if the run is a single
        // measurement or no time passed between them).
        let dt = run.span_s();
        let (x, p) = M::restart((run.z_nm, run.r_nm2), (z_nm, r_nm2), dt, &self.tuning);
        if !(x.iter().chain(p.iter()).all(|v| v.is_finite())) {
            self.rejected = None;
            return result;
        }
        self.x = x;
        self.p = keep_positive_definite(p);
        self.q_step = SMatrix::zeros();
        self.rejected = None;
        Ok(self.stats.reacquired(r_nm2))
    }

    /// Eq. 11, second row: fuses the object's own defocus change `dz_nm` (stage motion already
    /// removed) over the last `span_s` seconds, variance `r_nm2`.
    pub fn update_increment(
        &mut self,
        dz_nm: f32,
        r_nm2: f32,
        span_s: f32,
    ) -> Result<Innovation, Rejection> {
        if !(span_s.is_finite() && span_s > 0.0) {
            return Err(self.count_rejection(Rejection::OutOfOrder));
        }
        self.update(M::increment_row(span_s), dz_nm, r_nm2)
    }

    /// Fuses the scalar measurement `z = h x + e`, `var(e) = r`, with the Mahalanobis gate
    /// `(z - h x)^2 / S <= gate_sigma^2` and the Joseph-form covariance update
    /// `P = (I - K h) P (I - K h)^T + K r K^T`, which keeps `P` symmetric positive definite
    /// for any gain (unlike `(I - K h) P`).
    pub fn update(&mut self, h: SVector<f32, N>, z: f32, r: f32) -> Result<Innovation, Rejection> {
        check_measurement(z, r).map_err(|why| self.count_rejection(why))?;
        if !h.iter().all(|v| v.is_finite()) {
            return Err(self.count_rejection(Rejection::NotFinite));
        }
        if !self.started {
            return Err(self.count_rejection(Rejection::NotStarted));
        }
        let residual = z - h.dot(&self.x);
        let innovation_of = |p: &SMatrix<f32, N, N>| {
            let ph = p * h;
            let s = h.dot(&ph) + r;
            (ph, s, residual * residual / s)
        };
        let (mut ph, mut s, mut distance2) = innovation_of(&self.p);
        if !(s.is_finite() && s > 0.0 && distance2.is_finite()) {
            return Err(self.count_rejection(Rejection::NotFinite));
        }
        let gate = self.tuning.gate_sigma;
        let factor = self.tuning.manoeuvre_noise_factor;
        let mut manoeuvre = false;
        if distance2 > self.tuning.manoeuvre_nis && factor > 1.0 {
            // Manoeuvre compensation: this step's process noise times `factor`.
            let boosted = keep_positive_definite(self.p + self.q_step * (factor - 1.0));
            let (ph_b, s_b, d2_b) = innovation_of(&boosted);
            if s_b.is_finite() && s_b > 0.0 && d2_b.is_finite() && d2_b <= gate * gate {
                self.p = boosted;
                (ph, s, distance2) = (ph_b, s_b, d2_b);
                manoeuvre = true;
            }
        }
        let innovation = Innovation {
            residual,
            variance: s,
            distance2,
        };
        if distance2 > gate * gate {
            return Err(self.count_rejection(Rejection::Outlier));
        }
        let k = ph / s;
        let x = self.x + k * residual;
        // Joseph form with A = I - K h^T.
        let a = SMatrix::<f32, N, N>::identity() - k * h.transpose();
        let p = symmetric(a * self.p * a.transpose() + k * r * k.transpose());
        if !(x.iter().chain(p.iter()).all(|v| v.is_finite())) {
            return Err(self.count_rejection(Rejection::NotFinite));
        }
        self.x = x;
        self.p = keep_positive_definite(p);
        // One boost per prediction: a second measurement of the same frame gets none.
        self.q_step = SMatrix::zeros();
        self.stats.accepted = self.stats.accepted.saturating_add(1);
        if manoeuvre {
            self.stats.manoeuvres = self.stats.manoeuvres.saturating_add(1);
        }
        Ok(innovation)
    }
}

/// Value finite, variance finite and > 0.
pub(crate) fn check_measurement(z: f32, r: f32) -> Result<(), Rejection> {
    if !(z.is_finite() && r.is_finite()) {
        return Err(Rejection::NotFinite);
    }
    if r <= 0.0 {
        return Err(Rejection::BadVariance);
    }
    Ok(())
}

/// The upper triangle mirrored into the lower: rounding in `A P A^T` can leave the two
/// off-diagonals a bit apart, and the filter keeps one value for both.
pub(crate) fn symmetric<const N: usize>(mut p: SMatrix<f32, N, N>) -> SMatrix<f32, N, N> {
    for i in 0..N {
        for j in 0..i {
            p[(i, j)] = p[(j, i)];
        }
    }
    p
}

/// Rounding can leave a Joseph-form result a hair off positive definite when one direction is
/// nearly certain; pull it back (diagonals above 0, each correlation below 1). A no-op for
/// every well-conditioned covariance, so it never changes results that the reference check
/// sees. For `N = 2` this bounds the determinant above 0; for larger `N` it bounds each pair.
pub(crate) fn keep_positive_definite<const N: usize>(
    mut p: SMatrix<f32, N, N>,
) -> SMatrix<f32, N, N> {
    for i in 0..N {
        p[(i, i)] = p[(i, i)].max(f32::MIN_POSITIVE);
    }
    for i in 0..N {
        for j in (i + 1)..N {
            let bound = libm::sqrtf(p[(i, i)]) * libm::sqrtf(p[(j, j)]) * (1.0 - 1e-6);
            let v = p[(i, j)].clamp(-bound, bound);
            p[(i, j)] = v;
            p[(j, i)] = v;
        }
    }
    p
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn tuning(q: f32, gate: f32) -> FilterTuning {
        FilterTuning {
            process_noise_nm2_per_s3: q,
            gate_sigma: gate,
            initial_rate_variance_nm2_per_s2: 1.0e6,
            // Paper 1's plain filter; the issue-16 tests below turn these on.
            manoeuvre_nis: 4.0,
            manoeuvre_noise_factor: 1.0,
            reacquire_after: 0,
            imm: None,
        }
    }

    use crate::test_support::Gauss;

    fn is_spd(p: [[f32; 2]; 2]) -> bool {
        p[0][1] == p[1][0]
            && p[0][0] > 0.0
            && p[1][1] > 0.0
            && f64::from(p[0][0]) * f64::from(p[1][1]) > f64::from(p[0][1]).powi(2)
    }

    #[test]
    fn converges_to_a_constant() {
        // A static object 1234 nm out of focus, sigma 50 nm, 100 frames/s.
        let mut f = KalmanFilter::new(tuning(1.0, 5.0));
        let mut g = Gauss(0x1234_5678);
        f.start(1234.0 + 50.0 * g.next() as f32, 2500.0).unwrap();
        for _ in 1..200 {
            f.predict(0.01, 0.0);
            f.update_absolute(1234.0 + 50.0 * g.next() as f32, 2500.0)
                .unwrap();
        }
        let [d, v] = f.state();
        let p = f.covariance();
        // A line fitted to 200 samples of sigma 50 has an end-point sigma of
        // 50 * sqrt((4n - 2) / (n (n + 1))) = 7.05 nm; the filter's own sigma agrees.
        let sigma = p[0][0].sqrt();
        println!("defocus {d} nm, rate {v} nm/s, sigma {sigma} nm");
        assert!((sigma - 7.05).abs() < 0.3, "sigma {sigma}");
        assert!((d - 1234.0).abs() < 3.0 * 7.05, "defocus {d}");
        assert!(
            v.abs() < 3.0 * 50.0 * 12f32.sqrt() / (200f32.powf(1.5) * 0.01),
            "rate {v}"
        );
        assert_eq!(f.stats().accepted, 200);
    }

    #[test]
    fn tracks_a_ramp_and_learns_its_rate() {
        // 1 um/s, no noise, from a start that knows no rate.
        let mut f = KalmanFilter::new(tuning(1.0e5, 5.0));
        f.start(0.0, 2500.0).unwrap();
        for k in 1..=300 {
            f.predict(0.01, 0.0);
            f.update_absolute(10.0 * k as f32, 2500.0).unwrap();
        }
        let [d, v] = f.state();
        assert!((d - 3000.0).abs() < 2.0, "defocus {d}");
        assert!((v - 1000.0).abs() < 10.0, "rate {v}");
    }

    #[test]
    fn stage_motion_is_a_control_input() {
        let mut f = KalmanFilter::new(tuning(1.0e3, 5.0));
        f.start(500.0, 100.0).unwrap();
        let p_before = f.covariance();
        // The stage moved +2 um: the defocus follows exactly, the rate and P do not notice.
        f.predict(0.0, 2000.0);
        assert_eq!(f.state(), [2500.0, 0.0]);
        assert_eq!(f.covariance(), p_before);
    }

    #[test]
    fn increments_alone_set_the_rate() {
        let mut f = KalmanFilter::new(tuning(1.0, 5.0));
        f.start(0.0, 100.0).unwrap();
        // 20 nm per 10 ms frame: 2 um/s.
        for _ in 0..50 {
            f.predict(0.01, 0.0);
            f.update_increment(20.0, 4.0, 0.01).unwrap();
        }
        let [_, v] = f.state();
        assert!((v - 2000.0).abs() < 5.0, "rate {v}");
    }

    #[test]
    fn gate_rejects_a_ten_sigma_outlier_and_counts_it() {
        let mut f = KalmanFilter::new(tuning(1.0e3, 5.0));
        f.start(0.0, 2500.0).unwrap();
        for _ in 0..20 {
            f.predict(0.01, 0.0);
            f.update_absolute(0.0, 2500.0).unwrap();
        }
        f.predict(0.01, 0.0);
        let before = (f.state(), f.covariance());
        let s = f.covariance()[0][0] + 2500.0;
        let outlier = 10.0 * s.sqrt();
        assert_eq!(f.update_absolute(outlier, 2500.0), Err(Rejection::Outlier));
        assert_eq!((f.state(), f.covariance()), before, "state untouched");
        assert_eq!(f.stats().outliers, 1);
        // 4.9 sigma passes a 5-sigma gate.
        let inn = f.update_absolute(4.9 * s.sqrt(), 2500.0).unwrap();
        assert!((inn.distance2 - 24.01).abs() < 0.01, "{}", inn.distance2);
        assert_eq!(
            f.stats(),
            FilterStats {
                accepted: 22,
                outliers: 1,
                invalid: 0,
                reacquisitions: 0,
                manoeuvres: 0,
            }
        );
    }

    #[test]
    fn non_finite_and_bad_variance_are_rejected() {
        let mut f = KalmanFilter::new(tuning(1.0e3, 5.0));
        assert_eq!(f.start(f32::NAN, 1.0), Err(Rejection::NotFinite));
        assert_eq!(f.start(0.0, 0.0), Err(Rejection::BadVariance));
        assert!(!f.is_started());
        assert_eq!(f.update_absolute(1.0, 1.0), Err(Rejection::NotStarted));
        f.start(0.0, 1.0).unwrap();
        let before = (f.state(), f.covariance());
        assert_eq!(f.update_absolute(f32::NAN, 1.0), Err(Rejection::NotFinite));
        assert_eq!(
            f.update_absolute(f32::INFINITY, 1.0),
            Err(Rejection::NotFinite)
        );
        assert_eq!(f.update_absolute(1.0, f32::NAN), Err(Rejection::NotFinite));
        assert_eq!(f.update_absolute(1.0, -1.0), Err(Rejection::BadVariance));
        assert_eq!(
            f.update_increment(1.0, 1.0, f32::NAN),
            Err(Rejection::OutOfOrder)
        );
        assert_eq!((f.state(), f.covariance()), before);
        assert_eq!(f.stats().invalid, 8);
        // A non-finite prediction step is ignored rather than poisoning the state.
        f.predict(f32::NAN, f32::INFINITY);
        assert_eq!((f.state(), f.covariance()), before);
    }

    #[test]
    fn invalid_tuning_is_named() {
        assert_eq!(
            validate_filter_tuning(&tuning(0.0, 5.0)),
            Err(TuningField::ProcessNoise)
        );
        assert_eq!(
            validate_filter_tuning(&tuning(1.0, f32::NAN)),
            Err(TuningField::GateSigma)
        );
        assert_eq!(validate_filter_tuning(&default_filter_tuning()), Ok(()));
        assert_eq!(
            KalmanFilter::new(tuning(-1.0, 5.0)).tuning(),
            default_filter_tuning()
        );
    }

    #[test]
    fn a_nearly_singular_covariance_stays_positive_definite_after_predict() {
        // Found by the proptest below: a tiny defocus variance, an increment that pins
        // the rate, then a prediction; f32 rounding made the determinant negative.
        let mut f = KalmanFilter::new(tuning(0.001, 1e6));
        f.start(0.0, 0.01).unwrap();
        let _ = f.update_increment(0.0, 26_957_708.0, 0.370_699_55);
        f.predict(0.325_601_9, 0.0);
        assert!(is_spd(f.covariance()), "{:?}", f.covariance());
    }

    /// Feeds `truth(t)` plus seeded N(0, 12 nm) noise at 50 frames/s for `frames` frames,
    /// variance (20 nm)^2 as the rig's GPR sends it, through the default filter; returns the
    /// filter, the fused errors and the longest run of gate rejections.
    fn run_default(truth: impl Fn(f32) -> f32, frames: u32) -> (KalmanFilter, Vec<f32>, u32) {
        let mut f = KalmanFilter::new(default_filter_tuning());
        let mut g = Gauss(0x0016_1616);
        let mut errors = Vec::new();
        let (mut run, mut longest) = (0, 0);
        f.start(truth(0.0), 400.0).unwrap();
        for k in 1..frames {
            let t = k as f32 * 0.02;
            f.predict(0.02, 0.0);
            let z = truth(t) + 12.0 * g.next() as f32;
            if f.update_absolute(z, 400.0).is_err() {
                run += 1;
                longest = longest.max(run);
            } else {
                run = 0;
            }
            errors.push(f.state()[0] - truth(t));
        }
        (f, errors, longest)
    }

    /// Triangle wave of amplitude `a` nm and period `p` s, as the rig's.
    fn triangle(a: f32, p: f32) -> impl Fn(f32) -> f32 {
        move |t| {
            let u = (t / p).rem_euclid(1.0);
            a * if u < 0.25 {
                4.0 * u
            } else if u < 0.75 {
                2.0 - 4.0 * u
            } else {
                4.0 * u - 4.0
            }
        }
    }

    #[test]
    fn issue16_turning_points_of_a_triangle_do_not_lock_the_filter_out() {
        // Issue 16's rows: 2.5 um / 5 s, 2 um / 3 s, 1 um / 2 s (4 s each, 200 frames). On
        // the rig the filter of issue 5 (q = 1e6, nothing else) stayed blind for about 1.5 s
        // after each turning point, with the estimate several um away.
        for (a, p) in [(2_500.0, 5.0), (2_000.0, 3.0), (1_000.0, 2.0)] {
            let (f, errors, longest) = run_default(triangle(a, p), 200);
            let worst = errors.iter().fold(0.0f32, |m, e| m.max(e.abs()));
            let rms = (errors.iter().map(|e| e * e).sum::<f32>() / errors.len() as f32).sqrt();
            println!("triangle {a} nm / {p} s: RMS {rms:.1} nm, worst {worst:.1} nm, longest lock-out {longest}, {:?}", f.stats());
            assert!(longest <= 5, "{a} / {p}: locked out for {longest} frames");
            assert!(worst < 150.0, "{a} / {p}: fused error reached {worst} nm");
            assert!(rms < 12.0, "{a} / {p}: RMS {rms} nm against the noise's 12");
        }
    }

    #[test]
    fn issue16_a_half_um_step_is_reacquired_within_two_frames() {
        let step = |t: f32| if t >= 1.0 { 500.0 } else { 0.0 };
        let (f, errors, longest) = run_default(step, 100);
        assert!(longest <= 2, "locked out for {longest} frames");
        assert_eq!(f.stats().reacquisitions, 1, "{:?}", f.stats());
        // Frame 50 is the step; two frames later the estimate is back on the measurements.
        for (k, e) in errors.iter().enumerate().skip(51) {
            assert!(e.abs() < 60.0, "frame {}: error {e} nm", k + 1);
        }
    }

    #[test]
    fn issue16_an_isolated_five_um_outlier_is_still_rejected() {
        let mut f = KalmanFilter::new(default_filter_tuning());
        f.start(0.0, 400.0).unwrap();
        for _ in 0..50 {
            f.predict(0.02, 0.0);
            f.update_absolute(0.0, 400.0).unwrap();
        }
        f.predict(0.02, 0.0);
        let before = (f.state(), f.covariance());
        assert_eq!(f.update_absolute(5_000.0, 400.0), Err(Rejection::Outlier));
        assert_eq!((f.state(), f.covariance()), before);
        // The next good measurement ends the run: no re-acquisition on the outlier.
        f.predict(0.02, 0.0);
        f.update_absolute(3.0, 400.0).unwrap();
        assert!(f.state()[0].abs() < 10.0, "{:?}", f.state());
        // Outliers on alternate sides never make a run either: the state is the prediction.
        let mut predicted = f;
        for k in 0..10 {
            f.predict(0.02, 0.0);
            predicted.predict(0.02, 0.0);
            let z = if k % 2 == 0 { 5_000.0 } else { -5_000.0 };
            assert_eq!(f.update_absolute(z, 400.0), Err(Rejection::Outlier));
        }
        let s = f.stats();
        assert_eq!((s.outliers, s.reacquisitions), (11, 0), "{s:?}");
        assert_eq!(f.state(), predicted.state());
    }

    #[test]
    fn issue16_manoeuvre_tuning_is_validated() {
        let with = |f: fn(&mut FilterTuning)| {
            let mut t = default_filter_tuning();
            f(&mut t);
            validate_filter_tuning(&t)
        };
        assert_eq!(
            with(|t| t.manoeuvre_nis = 0.0),
            Err(TuningField::ManoeuvreNis)
        );
        assert_eq!(
            with(|t| t.manoeuvre_noise_factor = 0.5),
            Err(TuningField::ManoeuvreNoiseFactor)
        );
        assert_eq!(
            with(|t| t.reacquire_after = 1),
            Err(TuningField::ReacquireAfter)
        );
        assert_eq!(with(|t| t.reacquire_after = 0), Ok(()));
    }

    /// One thing done to the filter.
    #[derive(Debug, Clone)]
    enum Step {
        Predict(f32, f32),
        Absolute(f32, f32),
        Increment(f32, f32, f32),
    }

    fn step_strategy() -> impl Strategy<Value = Step> {
        let dt = prop_oneof![0.0..0.05f32, 0.0..10.0f32, Just(0.0f32)];
        let var = prop_oneof![1e-3..1e-1f32, 1.0..1e4f32, 1e4..1e8f32];
        prop_oneof![
            (dt.clone(), -1e5..1e5f32).prop_map(|(dt, u)| Step::Predict(dt, u)),
            (-1e5..1e5f32, var.clone()).prop_map(|(z, r)| Step::Absolute(z, r)),
            (-1e4..1e4f32, var, 1e-4..1.0f32).prop_map(|(z, r, s)| Step::Increment(z, r, s)),
        ]
    }

    proptest! {
        // A fixed seed: the same cases on every run (a failure is reproducible, never luck).
        #![proptest_config(ProptestConfig {
            cases: 256,
            rng_seed: proptest::test_runner::RngSeed::Fixed(0x5eed_ca1f),
            ..ProptestConfig::default()
        })]

        /// Whatever is fed in (any gate outcome), P stays symmetric positive definite and finite.
        #[test]
        fn covariance_stays_symmetric_positive_definite(
            q in prop_oneof![1e-3..1.0f32, 1.0..1e7f32],
            gate in prop_oneof![0.5..5.0f32, Just(1e6f32)],
            start in (-1e5..1e5f32, 1e-2..1e6f32),
            steps in proptest::collection::vec(step_strategy(), 1..200),
        ) {
            let mut f = KalmanFilter::new(tuning(q, gate));
            f.start(start.0, start.1).unwrap();
            for s in steps {
                match s {
                    Step::Predict(dt, u) => f.predict(dt, u),
                    Step::Absolute(z, r) => { let _ = f.update_absolute(z, r); }
                    Step::Increment(z, r, span) => { let _ = f.update_increment(z, r, span); }
                }
                if f.is_started() {
                    let p = f.covariance();
                    prop_assert!(is_spd(p), "not SPD: {:?}", p);
                    prop_assert!(f.state().iter().all(|v| v.is_finite()));
                }
            }
        }
    }
}
