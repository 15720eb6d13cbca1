//! The trapezoidal velocity profile of one stepper move, in steps and seconds.
//!
//! A move of `steps` starts at velocity `v0`, accelerates at `a` to a peak
//! `vp <= v_max`, cruises, and decelerates at `a` to rest exactly at the last
//! step. If there is not room to reach `v_max` the profile is a triangle. This
//! module owns the kinematics only: it never touches a pin or a clock, and it
//! is total (no input makes it panic or return NaN-driven garbage: every
//! square root is taken of a clamped, non-negative value).

/// A planned move: the time at which each step is due, measured from the move's start.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct Trapezoid {
    steps: u32,
    v0: f64,
    vp: f64,
    a: f64,
    /// Distance (steps) and time (s) of the acceleration phase.
    x1: f64,
    t1: f64,
    /// Distance (steps) and time (s) of the cruise phase.
    xc: f64,
    tc: f64,
    /// Whole duration, s.
    total_s: f64,
}

/// Smallest velocity or acceleration used, so divisions stay finite.
const TINY: f64 = 1e-9;

impl Trapezoid {
    /// Plans `steps` steps from velocity `v0` with at most `v_max` (steps/s) and acceleration `a` (steps/s^2).
    pub(crate) fn new(steps: u32, v0: f64, v_max: f64, a: f64) -> Self {
        let a = if a.is_finite() && a > TINY { a } else { TINY };
        let v_max = if v_max.is_finite() && v_max > TINY {
            v_max
        } else {
            TINY
        };
        let v0 = if v0.is_finite() && v0 > 0.0 {
            v0.min(v_max)
        } else {
            0.0
        };
        let n = f64::from(steps);
        // Triangle peak: accelerate from v0 and decelerate to 0 over exactly n steps.
        let v_tri = libm::sqrt((a * n + 0.5 * v0 * v0).max(0.0));
        let vp = v_max.min(v_tri).max(v0).max(TINY);
        let x1 = ((vp * vp - v0 * v0) / (2.0 * a)).max(0.0);
        let t1 = ((vp - v0) / a).max(0.0);
        let x3 = vp * vp / (2.0 * a);
        let xc = (n - x1 - x3).max(0.0);
        let tc = xc / vp;
        let total_s = t1 + tc + vp / a;
        Trapezoid {
            steps,
            v0,
            vp,
            a,
            x1,
            t1,
            xc,
            tc,
            total_s,
        }
    }

    /// Number of steps in the move.
    pub(crate) fn steps(&self) -> u32 {
        self.steps
    }

    /// Peak velocity, steps/s.
    pub(crate) fn peak_velocity(&self) -> f64 {
        self.vp
    }

    /// Duration from start to the last step, s.
    #[cfg(test)]
    pub(crate) fn duration_s(&self) -> f64 {
        self.total_s
    }

    /// Time (s after the start) at which the position reaches `k` steps.
    pub(crate) fn time_of_step_s(&self, k: u32) -> f64 {
        if k >= self.steps {
            return self.total_s;
        }
        let x = f64::from(k);
        if x <= self.x1 {
            (libm::sqrt((self.v0 * self.v0 + 2.0 * self.a * x).max(0.0)) - self.v0) / self.a
        } else if x <= self.x1 + self.xc {
            self.t1 + (x - self.x1) / self.vp
        } else {
            let remaining = (f64::from(self.steps) - x).max(0.0);
            (self.total_s - libm::sqrt(2.0 * remaining / self.a)).max(self.t1 + self.tc)
        }
    }

    /// Velocity (steps/s) when the position is `k` steps.
    pub(crate) fn velocity_at_step(&self, k: u32) -> f64 {
        if k >= self.steps {
            return 0.0;
        }
        let x = f64::from(k);
        if x <= self.x1 {
            libm::sqrt((self.v0 * self.v0 + 2.0 * self.a * x).max(0.0))
        } else if x <= self.x1 + self.xc {
            self.vp
        } else {
            let remaining = (f64::from(self.steps) - x).max(0.0);
            libm::sqrt(2.0 * self.a * remaining).min(self.vp)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn long_move_has_trapezoid_duration() {
        // 1 mm at 40 nm/step = 25_000 steps; 2 mm/s = 50_000 steps/s; 20 mm/s^2 = 500_000 steps/s^2.
        let p = Trapezoid::new(25_000, 0.0, 50_000.0, 500_000.0);
        assert!((p.duration_s() - (0.5 + 0.1)).abs() < 1e-9);
        assert!((p.peak_velocity() - 50_000.0).abs() < 1e-9);
        // First step after sqrt(2 / a) = 2 ms.
        assert!((p.time_of_step_s(1) - 0.002).abs() < 1e-9);
        assert!((p.time_of_step_s(25_000) - 0.6).abs() < 1e-12);
    }

    #[test]
    fn short_move_is_a_triangle() {
        // 1000 steps < v^2/a = 5000 steps: T = 2 sqrt(n / a).
        let p = Trapezoid::new(1_000, 0.0, 50_000.0, 500_000.0);
        let expected = 2.0 * libm::sqrt(1_000.0 / 500_000.0);
        assert!((p.duration_s() - expected).abs() < 1e-9);
        assert!(p.peak_velocity() < 50_000.0);
    }

    #[test]
    fn step_times_increase_and_velocity_is_bounded() {
        let p = Trapezoid::new(20_000, 0.0, 50_000.0, 500_000.0);
        let mut last = 0.0;
        for k in 1..=20_000 {
            let t = p.time_of_step_s(k);
            assert!(t > last, "step {k} at {t} not after {last}");
            // Interval never shorter than the cruise period (up to float noise).
            assert!(t - last >= 1.0 / 50_000.0 - 1e-9);
            last = t;
            assert!(p.velocity_at_step(k) <= 50_000.0 + 1e-9);
        }
    }

    #[test]
    fn stopping_profile_starts_at_v0() {
        let v0 = 40_000.0;
        let a = 500_000.0;
        let n = libm::ceil(v0 * v0 / (2.0 * a)) as u32;
        let p = Trapezoid::new(n, v0, v0, a);
        assert!((p.peak_velocity() - v0).abs() < 1e-9);
        assert!((p.velocity_at_step(0) - v0).abs() < 1e-9);
        // Decelerating from v0 takes about v0 / a.
        assert!((p.duration_s() - v0 / a).abs() < 1.0 / v0);
    }

    #[test]
    fn degenerate_inputs_stay_finite() {
        for p in [
            Trapezoid::new(0, 0.0, 0.0, 0.0),
            Trapezoid::new(10, f64::NAN, f64::INFINITY, -1.0),
            Trapezoid::new(u32::MAX, 1e30, 1e30, 1e30),
        ] {
            for k in [0, 1, 5, p.steps()] {
                assert!(p.time_of_step_s(k).is_finite());
                assert!(p.velocity_at_step(k).is_finite());
            }
        }
    }
}
