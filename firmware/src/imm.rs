//! The interacting multiple model (IMM) depth filter: three motion models run side by side
//! and the measurements weigh them (issue 16).
//!
//! One constant-velocity model (paper 1's eq. 10) cannot be right for every motion a rig
//! sees. A sine's turning points need its acceleration; a random walk has no rate to
//! extrapolate, and a constant-velocity model invents one from the noise; a triangle is
//! constant velocity until it turns. The IMM (Blom and Bar-Shalom, "The interacting
//! multiple model algorithm for systems with Markovian switching coefficients", IEEE TAC
//! 33(8), 1988; Bar-Shalom, Li and Kirubarajan, *Estimation with Applications to Tracking
//! and Navigation*, 2001, ch. 11.6) keeps one estimate per model and a probability `mu_j`
//! that the motion follows model `j` now. All three share the state `x = [d, v, a]`
//! (defocus nm, own rate nm/s, own acceleration nm/s^2; `u` the known stage displacement):
//!
//! ```text
//! CA: F = [[1, dt, dt^2/2], [0, 1, dt], [0, 0, 1]],  Q = j [[dt^5/20, dt^4/8, dt^3/6],
//!                                                          [dt^4/8, dt^3/3, dt^2/2],
//!                                                          [dt^3/6, dt^2/2, dt]]   (white jerk)
//! CV: F = [[1, dt, 0], [0, 1, 0], [0, 0, 0]],  Q = q [[dt^3/3, dt^2/2, 0], [dt^2/2, dt, 0], 0]
//! RW: F = diag(1, 0, 0),                       Q = diag(w dt, 0, 0)            (white rate)
//! x(t) = F x(t - dt) + [1, 0, 0]^T u
//! ```
//!
//! (CV is eq. 10 with the acceleration held at 0; RW holds rate and acceleration at 0.)
//! One cycle (ibid., ch. 11.6.6), with the Markov chain `pi[i][j]` (stay with
//! probability `p`, otherwise either other model):
//!
//! 1. Mixing: `c_j = sum_i pi_ij mu_i`, `w_ij = pi_ij mu_i / c_j`,
//!    `x0_j = sum_i w_ij x_i`, `P0_j = sum_i w_ij (P_i + (x_i - x0_j)(x_i - x0_j)^T)`.
//! 2. Each model predicts from its mixed estimate; `mu = c`.
//! 3. The gate: the measurement against the *combined* prediction
//!    `x = sum_j mu_j x_j`, `P = sum_j mu_j (P_j + (x_j - x)(x_j - x)^T)`, the same
//!    Mahalanobis gate and re-acquisition as [`crate::Kalman`] (a single outlier is
//!    rejected, a run of agreeing ones restarts every model by two-point differencing).
//! 4. Each model updates (Joseph form) and `mu_j` becomes `c_j N(res_j; 0, S_j)`,
//!    normalised. The estimate is the combined one.
//!
//! No time (`dt = 0`, a second measurement of one frame) mixes nothing: no switch can
//! have happened. Manoeuvre compensation is not used: the switch to CA or RW is the
//! compensation.

use nalgebra::{SMatrix, SVector};
use zfocus_protocol::{FilterTuning, ImmTuning, Rejection};

use crate::kalman::{
    check_measurement, keep_positive_definite, symmetric, FilterStats, Innovation, RejectedRun,
};

type V3 = SVector<f32, 3>;
type M3 = SMatrix<f32, 3, 3>;

/// Models: constant acceleration, constant velocity, random walk.
const MODELS: usize = 3;

/// The acceleration's variance when a filter starts, (nm/s^2)^2: (100 um/s^2)^2, more
/// than any object on a microscope stage reaches.
pub const INITIAL_ACCELERATION_VARIANCE: f32 = 1.0e10;

/// The lowest a model's probability falls: a model that has not fitted for a while must
/// still be able to take over within a few frames.
const MIN_PROBABILITY: f32 = 1.0e-6;

/// The IMM's tuning in [`crate::default_filter_tuning`], chosen by replaying the tracking
/// family's GPR depths with the input-noise sigma (platform-a, 4-feature GPR, seed 1; `zfocus
/// fuse` over `track --family --sigma-scale input-noise --out`) over a grid of stay
/// probability {0.9, 0.95} x velocity noise {3e7, 1e8, 3e8, 1e9} x jerk noise {3e7, 1e8,
/// 3e8, 1e9} x walk noise {3e4, 1e5, 3e5}. Worst fused / raw over the sines, triangles and
/// walks, and over the periods of at least 3 s: this point 0.94 / 0.67, its grid
/// neighbours 0.93-0.97 / 0.65-0.69 (a plateau); walk noise 3e4 fails the faster walk
/// (1.56-1.78), velocity noise 3e7 the 3 s triangles (0.79-1.07), stay probability 0.95
/// most rows by 0.01-0.05.
pub const fn default_imm_tuning() -> ImmTuning {
    ImmTuning {
        jerk_noise_nm2_per_s5: 1.0e8,
        velocity_noise_nm2_per_s3: 3.0e8,
        walk_noise_nm2_per_s: 3.0e5,
        stay_probability: 0.9,
    }
}

/// The IMM filter over [CA, CV, RW] (see the module docs).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Imm {
    tuning: FilterTuning,
    imm: ImmTuning,
    x: [V3; MODELS],
    p: [M3; MODELS],
    mu: [f32; MODELS],
    started: bool,
    stats: FilterStats,
    rejected: Option<RejectedRun>,
}

fn transition(model: usize, dt: f32) -> M3 {
    match model {
        0 => M3::new(1.0, dt, 0.5 * dt * dt, 0.0, 1.0, dt, 0.0, 0.0, 1.0),
        1 => M3::new(1.0, dt, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0),
        _ => M3::new(1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
    }
}

fn process_noise(model: usize, imm: &ImmTuning, dt: f32) -> M3 {
    let (dt2, dt3) = (dt * dt, dt * dt * dt);
    match model {
        0 => {
            let j = imm.jerk_noise_nm2_per_s5;
            let (dt4, dt5) = (dt3 * dt, dt3 * dt2);
            M3::new(
                dt5 / 20.0,
                dt4 / 8.0,
                dt3 / 6.0,
                dt4 / 8.0,
                dt3 / 3.0,
                dt2 / 2.0,
                dt3 / 6.0,
                dt2 / 2.0,
                dt,
            ) * j
        }
        1 => {
            let q = imm.velocity_noise_nm2_per_s3;
            M3::new(
                q * dt3 / 3.0,
                q * dt2 / 2.0,
                0.0,
                q * dt2 / 2.0,
                q * dt,
                0.0,
                0.0,
                0.0,
                0.0,
            )
        }
        _ => {
            let mut m = M3::zeros();
            m[(0, 0)] = imm.walk_noise_nm2_per_s * dt;
            m
        }
    }
}

/// `h` of an increment over `span_s` seconds for the state `[d, v, a]` at its end:
/// `d(t) - d(t - span) = v span - a span^2 / 2`.
fn increment_row(span_s: f32) -> V3 {
    V3::new(0.0, span_s, -0.5 * span_s * span_s)
}

fn finite3(x: &V3, p: &M3) -> bool {
    x.iter().chain(p.iter()).all(|v| v.is_finite())
}

impl Imm {
    /// A filter that has not started. `tuning.imm` must be `Some` (it is the caller's
    /// switch); without it, [`default_imm_tuning`].
    pub fn new(tuning: FilterTuning) -> Self {
        Imm {
            tuning,
            imm: tuning.imm.unwrap_or(default_imm_tuning()),
            x: [V3::zeros(); MODELS],
            p: [M3::zeros(); MODELS],
            mu: [1.0 / MODELS as f32; MODELS],
            started: false,
            stats: FilterStats::default(),
            rejected: None,
        }
    }

    /// The tuning in use.
    pub fn tuning(&self) -> FilterTuning {
        self.tuning
    }

    /// Forgets the estimate; keeps the counters.
    pub fn reset(&mut self) {
        let stats = self.stats;
        *self = Imm::new(self.tuning);
        self.stats = stats;
    }

    /// Whether an absolute measurement has started the filter.
    pub fn is_started(&self) -> bool {
        self.started
    }

    /// The counters (`manoeuvres` stays 0: the IMM has no manoeuvre compensation).
    pub fn stats(&self) -> FilterStats {
        self.stats
    }

    pub(crate) fn restore_stats(&mut self, stats: FilterStats) {
        self.stats = stats;
    }

    /// The model probabilities `[CA, CV, RW]`.
    pub fn probabilities(&self) -> [f32; MODELS] {
        self.mu
    }

    /// The combined estimate and covariance (step 3 of the module docs).
    fn combined(&self, mu: &[f32; MODELS]) -> (V3, M3) {
        let mut x = V3::zeros();
        for (xj, &m) in self.x.iter().zip(mu) {
            x += xj * m;
        }
        let mut p = M3::zeros();
        for ((xj, pj), &m) in self.x.iter().zip(&self.p).zip(mu) {
            let d = xj - x;
            p += (pj + d * d.transpose()) * m;
        }
        (x, symmetric(p))
    }

    /// The combined `[defocus nm, rate nm/s]`.
    pub fn state(&self) -> [f32; 2] {
        let (x, _) = self.combined(&self.mu);
        [x[0], x[1]]
    }

    /// The combined covariance of defocus and rate, as rows.
    pub fn covariance(&self) -> [[f32; 2]; 2] {
        let (_, p) = self.combined(&self.mu);
        [[p[(0, 0)], p[(0, 1)]], [p[(1, 0)], p[(1, 1)]]]
    }

    /// Counts a rejection decided outside the filter and returns it.
    pub fn count_rejection(&mut self, why: Rejection) -> Rejection {
        match why {
            Rejection::Outlier => self.stats.outliers = self.stats.outliers.saturating_add(1),
            _ => self.stats.invalid = self.stats.invalid.saturating_add(1),
        }
        why
    }

    fn start_all(&mut self, x: V3, p: M3) {
        let p = keep_positive_definite(p);
        self.x = [x; MODELS];
        self.p = [p; MODELS];
        self.started = true;
        self.rejected = None;
    }

    /// Starts every model at `x = [z, 0, 0]`, `P = diag(r, initial rate variance,
    /// INITIAL_ACCELERATION_VARIANCE)`, with equal probabilities. Not gated.
    pub fn start(&mut self, z_nm: f32, r_nm2: f32) -> Result<(), Rejection> {
        check_measurement(z_nm, r_nm2).map_err(|why| self.count_rejection(why))?;
        let p = M3::from_diagonal(&V3::new(
            r_nm2,
            self.tuning.initial_rate_variance_nm2_per_s2,
            INITIAL_ACCELERATION_VARIANCE,
        ));
        self.start_all(V3::new(z_nm, 0.0, 0.0), p);
        self.mu = [1.0 / MODELS as f32; MODELS];
        self.stats.accepted = self.stats.accepted.saturating_add(1);
        Ok(())
    }

    /// Steps 1 and 2: mixing (when time passed) and each model's prediction over `dt_s`
    /// with the stage displacement `stage_delta_nm`. Non-finite or negative `dt_s` counts
    /// as 0, a non-finite displacement as none; an overflow resets the filter.
    pub fn predict(&mut self, dt_s: f32, stage_delta_nm: f32) {
        if !self.started {
            return;
        }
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
        if dt > 0.0 {
            let stay = self.imm.stay_probability;
            let leave = (1.0 - stay) / (MODELS - 1) as f32;
            let pi = |i: usize, j: usize| if i == j { stay } else { leave };
            let mut c = [0.0f32; MODELS];
            for (j, cj) in c.iter_mut().enumerate() {
                *cj = (0..MODELS).map(|i| pi(i, j) * self.mu[i]).sum();
            }
            let mut xm = [V3::zeros(); MODELS];
            let mut pm = [M3::zeros(); MODELS];
            for j in 0..MODELS {
                for i in 0..MODELS {
                    xm[j] += self.x[i] * (pi(i, j) * self.mu[i] / c[j]);
                }
                for i in 0..MODELS {
                    let d = self.x[i] - xm[j];
                    pm[j] += (self.p[i] + d * d.transpose()) * (pi(i, j) * self.mu[i] / c[j]);
                }
            }
            self.x = xm;
            self.p = pm;
            self.mu = c;
        }
        let b = V3::new(1.0, 0.0, 0.0);
        for j in 0..MODELS {
            let f = transition(j, dt);
            let q = process_noise(j, &self.imm, dt);
            self.x[j] = f * self.x[j] + b * u;
            self.p[j] = keep_positive_definite(symmetric(f * self.p[j] * f.transpose() + q));
        }
        if let Some(run) = self.rejected.as_mut() {
            run.since_s += dt;
        }
        if !(0..MODELS).all(|j| finite3(&self.x[j], &self.p[j])) {
            self.reset();
        }
    }

    /// Eq. 11, first row, through the IMM: gated against the combined prediction; the
    /// `reacquire_after`-th agreeing rejection in a row restarts every model from the last
    /// two rejected values (as [`crate::Kalman::update_absolute`]).
    pub fn update_absolute(&mut self, z_nm: f32, r_nm2: f32) -> Result<Innovation, Rejection> {
        let h = V3::new(1.0, 0.0, 0.0);
        let (predicted, _) = self.combined(&self.mu);
        let result = self.update(h, z_nm, r_nm2);
        if result != Err(Rejection::Outlier) {
            self.rejected = None;
            return result;
        }
        let Some(run) = RejectedRun::advance(
            &mut self.rejected,
            z_nm,
            r_nm2,
            z_nm >= predicted[0],
            self.tuning.reacquire_after,
        ) else {
            return result;
        };
        let dt = run.span_s();
        let (x, p) = if dt.is_finite() && dt > 0.0 {
            let p01 = r_nm2 / dt;
            (
                V3::new(z_nm, (z_nm - run.z_nm) / dt, 0.0),
                M3::new(
                    r_nm2,
                    p01,
                    0.0,
                    p01,
                    (run.r_nm2 + r_nm2) / (dt * dt),
                    0.0,
                    0.0,
                    0.0,
                    INITIAL_ACCELERATION_VARIANCE,
                ),
            )
        } else {
            (
                V3::new(z_nm, 0.0, 0.0),
                M3::from_diagonal(&V3::new(
                    r_nm2,
                    self.tuning.initial_rate_variance_nm2_per_s2,
                    INITIAL_ACCELERATION_VARIANCE,
                )),
            )
        };
        if !finite3(&x, &p) {
            self.rejected = None;
            return result;
        }
        self.start_all(x, p);
        Ok(self.stats.reacquired(r_nm2))
    }

    /// Eq. 11, second row: the object's own defocus change over `span_s` seconds.
    pub fn update_increment(
        &mut self,
        dz_nm: f32,
        r_nm2: f32,
        span_s: f32,
    ) -> Result<Innovation, Rejection> {
        if !(span_s.is_finite() && span_s > 0.0) {
            return Err(self.count_rejection(Rejection::OutOfOrder));
        }
        self.update(increment_row(span_s), dz_nm, r_nm2)
    }

    /// Steps 3 and 4 of the module docs for the scalar measurement `z = h x + e`.
    fn update(&mut self, h: V3, z: f32, r: f32) -> Result<Innovation, Rejection> {
        check_measurement(z, r).map_err(|why| self.count_rejection(why))?;
        if !self.started {
            return Err(self.count_rejection(Rejection::NotStarted));
        }
        let (xc, pc) = self.combined(&self.mu);
        let residual = z - h.dot(&xc);
        let s = h.dot(&(pc * h)) + r;
        let distance2 = residual * residual / s;
        if !(s.is_finite() && s > 0.0 && distance2.is_finite()) {
            return Err(self.count_rejection(Rejection::NotFinite));
        }
        let innovation = Innovation {
            residual,
            variance: s,
            distance2,
        };
        let gate = self.tuning.gate_sigma;
        if distance2 > gate * gate {
            return Err(self.count_rejection(Rejection::Outlier));
        }
        let mut x = self.x;
        let mut p = self.p;
        let mut log_l = [0.0f32; MODELS];
        for j in 0..MODELS {
            let ph = self.p[j] * h;
            let sj = h.dot(&ph) + r;
            let res = z - h.dot(&self.x[j]);
            let k = ph / sj;
            x[j] = self.x[j] + k * res;
            let a = M3::identity() - k * h.transpose();
            p[j] = keep_positive_definite(symmetric(
                a * self.p[j] * a.transpose() + k * r * k.transpose(),
            ));
            log_l[j] = -0.5 * res * res / sj - 0.5 * libm::logf(sj);
            if !(finite3(&x[j], &p[j]) && log_l[j].is_finite()) {
                return Err(self.count_rejection(Rejection::NotFinite));
            }
        }
        let best = log_l.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let mut mu = [0.0f32; MODELS];
        for j in 0..MODELS {
            mu[j] = self.mu[j] * libm::expf(log_l[j] - best);
        }
        let total: f32 = mu.iter().sum();
        if total.is_finite() && total > 0.0 {
            for m in mu.iter_mut() {
                *m = (*m / total).max(MIN_PROBABILITY);
            }
            let total: f32 = mu.iter().sum();
            for m in mu.iter_mut() {
                *m /= total;
            }
            self.mu = mu;
        }
        self.x = x;
        self.p = p;
        self.stats.accepted = self.stats.accepted.saturating_add(1);
        Ok(innovation)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fusion::DepthFilter;
    use crate::kalman::{default_filter_tuning, validate_filter_tuning};
    use crate::test_support::Gauss;
    use zfocus_protocol::TuningField;

    fn imm_tuning() -> FilterTuning {
        FilterTuning {
            imm: Some(default_imm_tuning()),
            ..default_filter_tuning()
        }
    }

    /// Runs `truth(k)` at 50 frames/s through `filter` with seeded noise as the rig's GPR
    /// makes it: N(0, 3 nm) in four frames of five, N(0, 30 nm) in the fifth (its steep
    /// bands), each measurement sent with its own variance. Returns the fused and raw RMS
    /// (nm) and the longest run of rejections.
    fn run(mut filter: DepthFilter, truth: impl Fn(u32) -> f32, frames: u32) -> (f32, f32, u32) {
        let mut g = Gauss(0x1616_0003);
        let (mut fused, mut raw) = (0.0f64, 0.0f64);
        let (mut run, mut longest) = (0, 0);
        filter.start(truth(0), 9.0).unwrap();
        for k in 1..frames {
            filter.predict(0.02, 0.0);
            let noise = if g.uniform() < 0.2 { 30.0 } else { 3.0 };
            let z = truth(k) + noise * g.next() as f32;
            if filter.update_absolute(z, noise * noise).is_err() {
                run += 1;
                longest = longest.max(run);
            } else {
                run = 0;
            }
            fused += f64::from(filter.state()[0] - truth(k)).powi(2);
            raw += f64::from(z - truth(k)).powi(2);
        }
        let n = f64::from(frames - 1);
        ((fused / n).sqrt() as f32, (raw / n).sqrt() as f32, longest)
    }

    /// A seeded random walk of `step` nm RMS per frame.
    fn walk(step: f32, frames: u32) -> impl Fn(u32) -> f32 {
        let mut g = Gauss(0x0057_a1c0);
        let mut path = vec![0.0f32];
        for _ in 1..frames {
            let last = *path.last().unwrap();
            path.push(last + step * g.next() as f32);
        }
        move |k| path[k as usize]
    }

    #[test]
    fn a_random_walk_is_followed_where_constant_velocity_extrapolates() {
        // 50 nm per frame: a rate exists in no frame. The constant-velocity filter carries
        // one anyway and gains little over the raw measurements; the IMM's random-walk
        // model takes over (this seed: CV 0.98, IMM 0.88).
        let cv = run(
            DepthFilter::new(default_filter_tuning()),
            walk(50.0, 1500),
            1500,
        );
        let (fused, raw, longest) = run(DepthFilter::new(imm_tuning()), walk(50.0, 1500), 1500);
        println!(
            "walk: CV {:.3}, IMM {:.3} (fused / raw)",
            cv.0 / cv.1,
            fused / raw
        );
        assert!(fused / raw < 0.93, "IMM {fused} / {raw}");
        assert!(fused < 0.95 * cv.0, "IMM {fused} against CV {}", cv.0);
        assert!(longest <= 2, "locked out for {longest} frames");
    }

    #[test]
    fn a_sine_is_smoothed_through_its_turning_points() {
        // 2 um / 3 s: the acceleration model follows the turns, so the noisy frames average
        // out far better than with constant velocity (this seed: CV 0.46, IMM 0.31).
        let sine =
            |k: u32| 2_000.0 * libm::sinf(2.0 * core::f32::consts::PI * k as f32 * 0.02 / 3.0);
        let cv = run(DepthFilter::new(default_filter_tuning()), sine, 1500);
        let (fused, raw, longest) = run(DepthFilter::new(imm_tuning()), sine, 1500);
        println!(
            "sine: CV {:.3}, IMM {:.3} (fused / raw)",
            cv.0 / cv.1,
            fused / raw
        );
        assert!(fused / raw < 0.4, "IMM {fused} / {raw}");
        assert!(fused < 0.8 * cv.0, "IMM {fused} against CV {}", cv.0);
        assert_eq!(longest, 0);
    }

    #[test]
    fn the_walk_model_wins_a_walk_and_the_motion_models_win_a_sine() {
        // Mean probability of the random-walk model over 300 frames, 10 nm of noise.
        let mean_walk_probability = |truth: &dyn Fn(u32) -> f32| {
            let mut f = Imm::new(imm_tuning());
            let mut g = Gauss(7);
            f.start(truth(0), 100.0).unwrap();
            let mut rw = 0.0;
            for k in 1..300 {
                f.predict(0.02, 0.0);
                let _ = f.update_absolute(truth(k) + 10.0 * g.next() as f32, 100.0);
                rw += f.probabilities()[2];
            }
            rw / 299.0
        };
        let walk = mean_walk_probability(&walk(50.0, 300));
        let sine = mean_walk_probability(&|k| 2_000.0 * libm::sinf(0.04 * k as f32));
        println!("mean random-walk probability: walk {walk:.3}, sine {sine:.3}");
        assert!(walk > 0.45, "walk {walk}");
        assert!(sine < 0.15, "sine {sine}");
    }

    #[test]
    fn a_single_outlier_is_rejected_and_a_step_is_reacquired_within_two_frames() {
        let mut f = Imm::new(imm_tuning());
        f.start(0.0, 400.0).unwrap();
        for _ in 0..50 {
            f.predict(0.02, 0.0);
            f.update_absolute(0.0, 400.0).unwrap();
        }
        f.predict(0.02, 0.0);
        let before = f;
        assert_eq!(f.update_absolute(5_000.0, 400.0), Err(Rejection::Outlier));
        // Nothing but the counter changed: the prediction stands.
        assert_eq!(
            (f.state(), f.covariance(), f.probabilities()),
            (before.state(), before.covariance(), before.probabilities())
        );
        f.predict(0.02, 0.0);
        f.update_absolute(2.0, 400.0).unwrap();
        // A 0.5 um step: rejected once, then the filter restarts on it.
        f.predict(0.02, 0.0);
        assert_eq!(f.update_absolute(500.0, 400.0), Err(Rejection::Outlier));
        f.predict(0.02, 0.0);
        f.update_absolute(500.0, 400.0).unwrap();
        assert!((f.state()[0] - 500.0).abs() < 1.0, "{:?}", f.state());
        let s = f.stats();
        assert_eq!(
            (s.outliers, s.reacquisitions, s.accepted),
            (2, 1, 53),
            "{s:?}"
        );
    }

    #[test]
    fn a_known_stage_move_shifts_every_model_and_no_time_mixes_nothing() {
        let mut f = Imm::new(imm_tuning());
        f.start(1_000.0, 400.0).unwrap();
        f.predict(0.0, 250.0);
        assert_eq!(f.state(), [1_250.0, 0.0]);
        assert_eq!(f.probabilities(), [1.0 / 3.0; 3]);
        // An increment says the object moved 20 nm over 0.02 s: a rate appears.
        f.predict(0.02, 0.0);
        f.update_increment(20.0, 4.0, 0.02).unwrap();
        assert!(f.state()[1] > 500.0, "{:?}", f.state());
    }

    #[test]
    fn bad_input_changes_nothing_and_bad_tuning_is_named() {
        let mut f = Imm::new(imm_tuning());
        assert_eq!(f.update_absolute(0.0, 1.0), Err(Rejection::NotStarted));
        f.start(0.0, 1.0).unwrap();
        let before = f.state();
        assert_eq!(f.update_absolute(f32::NAN, 1.0), Err(Rejection::NotFinite));
        assert_eq!(f.update_absolute(0.0, 0.0), Err(Rejection::BadVariance));
        assert_eq!(
            f.update_increment(0.0, 1.0, 0.0),
            Err(Rejection::OutOfOrder)
        );
        f.predict(f32::INFINITY, f32::NAN);
        assert_eq!(f.state(), before);
        assert_eq!(f.stats().invalid, 4);
        let with = |g: fn(&mut ImmTuning)| {
            let mut imm = default_imm_tuning();
            g(&mut imm);
            validate_filter_tuning(&FilterTuning {
                imm: Some(imm),
                ..default_filter_tuning()
            })
        };
        assert_eq!(
            with(|t| t.jerk_noise_nm2_per_s5 = 0.0),
            Err(TuningField::ImmJerkNoise)
        );
        assert_eq!(
            with(|t| t.walk_noise_nm2_per_s = f32::NAN),
            Err(TuningField::ImmWalkNoise)
        );
        assert_eq!(
            with(|t| t.stay_probability = 1.0),
            Err(TuningField::ImmStayProbability)
        );
        assert_eq!(
            with(|t| t.stay_probability = 0.3),
            Err(TuningField::ImmStayProbability)
        );
        assert_eq!(with(|_| ()), Ok(()));
        // An invalid IMM tuning falls back to the default filter, as any invalid tuning.
        let bad = FilterTuning {
            imm: Some(ImmTuning {
                stay_probability: 2.0,
                ..default_imm_tuning()
            }),
            ..default_filter_tuning()
        };
        assert!(matches!(
            DepthFilter::new(bad),
            DepthFilter::ConstantVelocity(_)
        ));
        assert!(matches!(
            DepthFilter::new(imm_tuning()),
            DepthFilter::Imm(_)
        ));
    }
}
