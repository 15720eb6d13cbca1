//! Object motion along z, and how it combines with the stage into a frame's defocus.
//!
//! Owns the trajectories of paper 1's experiments (the piezo stage moved the printed
//! objects along "sinusoidal, triangular, or random trajectories" in z, in discrete or
//! continuous mode); knows nothing about optics or the rig's own stage model.

use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;

use super::config::positive;
use super::error::CameraError;

/// The frame's defocus (DESIGN.md): `defocus = z_object - z_focal_plane`, positive when
/// the object is beyond the focal plane; the object sits on the piezo stage, and moving
/// the piezo by `+d` moves it by `+d`, so `z_object = object_z_um + stage_z_um`.
pub fn defocus_um(object_z_um: f64, stage_z_um: f64, focal_plane_z_um: f64) -> f64 {
    object_z_um + stage_z_um - focal_plane_z_um
}

/// The object's own z over time, um (its reference plane, relative to the stage).
#[derive(Debug, Clone, PartialEq)]
pub enum Trajectory {
    /// Not moving.
    Static {
        /// Constant z.
        z_um: f64,
    },
    /// `center + amplitude * sin(2 pi t / period)`.
    Sine {
        /// Mean z.
        center_um: f64,
        /// Peak excursion.
        amplitude_um: f64,
        /// Period, > 0.
        period_s: f64,
    },
    /// A triangle wave with the sine's phase: from the centre up to `+amplitude` at a
    /// quarter period, down to `-amplitude` at three quarters, back at one period.
    Triangle {
        /// Mean z.
        center_um: f64,
        /// Peak excursion.
        amplitude_um: f64,
        /// Period, > 0.
        period_s: f64,
    },
    /// A seeded random walk; see [`RandomWalk::new`].
    RandomWalk(RandomWalk),
    /// A square wave: `low` for the first half of each period, `low + step` for the second
    /// (a step every half period, for the filter's step response).
    Steps {
        /// z of the lower level.
        low_um: f64,
        /// Height of each step (negative: downwards first).
        step_um: f64,
        /// Period, > 0.
        period_s: f64,
    },
    /// A climb and a return (issue 20): from `start`, up by `amplitude` at `rate` (down for
    /// a negative amplitude), back the same way at the same rate, then at rest at `start`.
    /// With `return_after_s` set, the object rests at the top for that long before coming
    /// back (`f64::INFINITY`: it climbs and stops).
    Ramp {
        /// Where it starts and ends.
        start_um: f64,
        /// The climb, um (negative: it sinks).
        amplitude_um: f64,
        /// Speed of the climb and the return, um/s, > 0.
        rate_um_per_s: f64,
        /// Rest at the top before the return, s (>= 0; infinite: no return).
        hold_s: f64,
    },
    /// Another trajectory plus a steady drift: `base(t) + rate * t` (a slowly sinking
    /// sample, thermal drift of the stage).
    Drift {
        /// The motion the drift adds to.
        base: Box<Trajectory>,
        /// Drift rate, um/s.
        rate_um_per_s: f64,
    },
}

impl Trajectory {
    /// This trajectory with a constant drift of `rate_um_per_s` added (itself when the
    /// rate is 0).
    pub fn with_drift(self, rate_um_per_s: f64) -> Trajectory {
        if rate_um_per_s == 0.0 {
            self
        } else {
            Trajectory::Drift {
                base: Box::new(self),
                rate_um_per_s,
            }
        }
    }

    /// A validated sine.
    pub fn sine(center_um: f64, amplitude_um: f64, period_s: f64) -> Result<Self, CameraError> {
        let t = Self::Sine {
            center_um,
            amplitude_um,
            period_s,
        };
        t.validate()?;
        Ok(t)
    }

    /// A validated triangle.
    pub fn triangle(center_um: f64, amplitude_um: f64, period_s: f64) -> Result<Self, CameraError> {
        let t = Self::Triangle {
            center_um,
            amplitude_um,
            period_s,
        };
        t.validate()?;
        Ok(t)
    }

    /// Checks the parameters, naming the first bad one.
    pub fn validate(&self) -> Result<(), CameraError> {
        match *self {
            Self::Static { z_um } => finite("trajectory.z_um", z_um),
            Self::Sine {
                center_um,
                amplitude_um,
                period_s,
            }
            | Self::Triangle {
                center_um,
                amplitude_um,
                period_s,
            } => {
                finite("trajectory.center_um", center_um)?;
                finite("trajectory.amplitude_um", amplitude_um)?;
                positive("trajectory.period_s", period_s, "a finite time > 0 s")
            }
            Self::Steps {
                low_um,
                step_um,
                period_s,
            } => {
                finite("trajectory.low_um", low_um)?;
                finite("trajectory.step_um", step_um)?;
                positive("trajectory.period_s", period_s, "a finite time > 0 s")
            }
            Self::Ramp {
                start_um,
                amplitude_um,
                rate_um_per_s,
                hold_s,
            } => {
                finite("trajectory.start_um", start_um)?;
                finite("trajectory.amplitude_um", amplitude_um)?;
                positive(
                    "trajectory.rate_um_per_s",
                    rate_um_per_s,
                    "a finite speed > 0 um/s",
                )?;
                if hold_s.is_nan() || hold_s < 0.0 {
                    return Err(CameraError::InvalidParameter {
                        name: "trajectory.hold_s",
                        value: hold_s,
                        expected: "a time >= 0 s (infinite: no return)",
                    });
                }
                Ok(())
            }
            Self::RandomWalk(_) => Ok(()), // validated when built
            Self::Drift {
                ref base,
                rate_um_per_s,
            } => {
                finite("trajectory.rate_um_per_s", rate_um_per_s)?;
                base.validate()
            }
        }
    }

    /// z at time `t_s`. Never panics: a trajectory that fails [`Self::validate`], or a
    /// non-finite `t_s`, gives its centre (or start).
    pub fn z_um(&self, t_s: f64) -> f64 {
        match self {
            Self::Static { z_um } => *z_um,
            Self::Sine {
                center_um,
                amplitude_um,
                period_s,
            } => {
                if !(t_s.is_finite() && *period_s > 0.0) {
                    return *center_um;
                }
                let phase = (t_s / period_s).rem_euclid(1.0);
                center_um + amplitude_um * (2.0 * std::f64::consts::PI * phase).sin()
            }
            Self::Triangle {
                center_um,
                amplitude_um,
                period_s,
            } => {
                if !(t_s.is_finite() && *period_s > 0.0) {
                    return *center_um;
                }
                let u = (t_s / period_s).rem_euclid(1.0);
                let tri = if u < 0.25 {
                    4.0 * u
                } else if u < 0.75 {
                    2.0 - 4.0 * u
                } else {
                    4.0 * u - 4.0
                };
                center_um + amplitude_um * tri
            }
            Self::Steps {
                low_um,
                step_um,
                period_s,
            } => {
                if !(t_s.is_finite() && *period_s > 0.0) {
                    return *low_um;
                }
                if (t_s / period_s).rem_euclid(1.0) < 0.5 {
                    *low_um
                } else {
                    low_um + step_um
                }
            }
            Self::Ramp {
                start_um,
                amplitude_um,
                rate_um_per_s,
                hold_s,
            } => {
                if !(t_s.is_finite() && t_s > 0.0 && *rate_um_per_s > 0.0) {
                    return *start_um;
                }
                let climb_s = amplitude_um.abs() / rate_um_per_s;
                let sign = amplitude_um.signum();
                let travelled = if t_s <= climb_s {
                    rate_um_per_s * t_s
                } else if t_s <= climb_s + hold_s {
                    amplitude_um.abs()
                } else {
                    (amplitude_um.abs() - rate_um_per_s * (t_s - climb_s - hold_s)).max(0.0)
                };
                start_um + sign * travelled
            }
            Self::RandomWalk(w) => w.z_um(t_s),
            Self::Drift {
                base,
                rate_um_per_s,
            } => {
                let drift = if t_s.is_finite() {
                    rate_um_per_s * t_s
                } else {
                    0.0
                };
                base.z_um(t_s) + drift
            }
        }
    }
}

/// A Gaussian random walk in z sampled every `dt_s`, linearly interpolated between
/// samples, reflected at `[min_um, max_um]` (paper 1 kept its objects between 46 and
/// 52 um), and fixed by its seed.
#[derive(Debug, Clone, PartialEq)]
pub struct RandomWalk {
    dt_s: f64,
    knots_um: Vec<f64>,
}

impl RandomWalk {
    /// Most samples one walk holds (e.g. 1 ms steps for 1000 s).
    pub const MAX_KNOTS: usize = 1_000_000;

    /// A walk from `start_um` with RMS step `rms_step_um` per `dt_s`, covering
    /// `duration_s` (after that it holds its last value).
    pub fn new(
        start_um: f64,
        rms_step_um: f64,
        dt_s: f64,
        bounds_um: (f64, f64),
        duration_s: f64,
        seed: u64,
    ) -> Result<Self, CameraError> {
        let (lo, hi) = bounds_um;
        finite("random_walk.min_um", lo)?;
        finite("random_walk.max_um", hi)?;
        if hi <= lo {
            return Err(CameraError::InvalidParameter {
                name: "random_walk.max_um",
                value: hi,
                expected: "greater than min_um",
            });
        }
        if !(start_um.is_finite() && (lo..=hi).contains(&start_um)) {
            return Err(CameraError::InvalidParameter {
                name: "random_walk.start_um",
                value: start_um,
                expected: "within [min_um, max_um]",
            });
        }
        if !(rms_step_um.is_finite() && rms_step_um >= 0.0) {
            return Err(CameraError::InvalidParameter {
                name: "random_walk.rms_step_um",
                value: rms_step_um,
                expected: "finite and >= 0",
            });
        }
        positive("random_walk.dt_s", dt_s, "a finite time > 0 s")?;
        positive("random_walk.duration_s", duration_s, "a finite time > 0 s")?;
        let steps = (duration_s / dt_s).ceil();
        if steps >= Self::MAX_KNOTS as f64 {
            return Err(CameraError::InvalidParameter {
                name: "random_walk.duration_s",
                value: duration_s,
                expected: "at most 1e6 steps of dt_s",
            });
        }
        let mut rng = SmallRng::seed_from_u64(seed);
        let mut z = start_um;
        let mut knots_um = Vec::with_capacity(steps as usize + 1);
        knots_um.push(z);
        for _ in 0..steps as usize {
            let n: f64 = rng.sample(StandardNormal);
            z += rms_step_um * n;
            // Reflect (repeatedly, for steps longer than the band).
            while z < lo || z > hi {
                z = if z < lo { 2.0 * lo - z } else { 2.0 * hi - z };
            }
            knots_um.push(z);
        }
        Ok(Self { dt_s, knots_um })
    }

    /// z at `t_s`: the start before 0, the last sample after the duration.
    pub fn z_um(&self, t_s: f64) -> f64 {
        let first = self.knots_um[0];
        if !t_s.is_finite() || t_s <= 0.0 {
            return first;
        }
        let x = t_s / self.dt_s;
        let i = x.floor() as usize;
        if i + 1 >= self.knots_um.len() {
            return self.knots_um[self.knots_um.len() - 1];
        }
        let f = x - i as f64;
        self.knots_um[i] * (1.0 - f) + self.knots_um[i + 1] * f
    }
}

fn finite(name: &'static str, v: f64) -> Result<(), CameraError> {
    if v.is_finite() {
        Ok(())
    } else {
        Err(CameraError::InvalidParameter {
            name,
            value: v,
            expected: "finite",
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_ramp_climbs_returns_and_rests() {
        let r = Trajectory::Ramp {
            start_um: 1.0,
            amplitude_um: 300.0,
            rate_um_per_s: 5.0,
            hold_s: 0.0,
        };
        r.validate().unwrap();
        for (t, z) in [
            (0.0, 1.0),
            (30.0, 151.0),
            (60.0, 301.0),
            (90.0, 151.0),
            (120.0, 1.0),
            (500.0, 1.0),
        ] {
            assert!(
                (r.z_um(t) - z).abs() < 1e-9,
                "t {t}: {} against {z}",
                r.z_um(t)
            );
        }
        let climb_and_stop = Trajectory::Ramp {
            start_um: 0.0,
            amplitude_um: -20.0,
            rate_um_per_s: 2.0,
            hold_s: f64::INFINITY,
        };
        climb_and_stop.validate().unwrap();
        assert!((climb_and_stop.z_um(5.0) + 10.0).abs() < 1e-12);
        assert!((climb_and_stop.z_um(1e6) + 20.0).abs() < 1e-12);
        let bad = Trajectory::Ramp {
            start_um: 0.0,
            amplitude_um: 1.0,
            rate_um_per_s: 0.0,
            hold_s: 0.0,
        };
        assert!(bad.validate().is_err());
    }

    #[test]
    fn periodic_trajectories_hit_their_extremes() {
        let s = Trajectory::sine(49.0, 3.0, 4.0).unwrap();
        assert!((s.z_um(1.0) - 52.0).abs() < 1e-12);
        assert!((s.z_um(3.0) - 46.0).abs() < 1e-12);
        let t = Trajectory::triangle(49.0, 3.0, 4.0).unwrap();
        assert!((t.z_um(0.0) - 49.0).abs() < 1e-12);
        assert!((t.z_um(1.0) - 52.0).abs() < 1e-12);
        assert!((t.z_um(2.0) - 49.0).abs() < 1e-12);
        assert!((t.z_um(3.0) - 46.0).abs() < 1e-12);
        assert!((t.z_um(0.5) - 50.5).abs() < 1e-12);
        assert!(Trajectory::sine(0.0, 1.0, 0.0).is_err());
        let bad = Trajectory::Sine {
            center_um: 1.0,
            amplitude_um: 1.0,
            period_s: -1.0,
        };
        assert_eq!(bad.z_um(0.3), 1.0);
    }

    #[test]
    fn steps_switch_every_half_period() {
        let s = Trajectory::Steps {
            low_um: 1.0,
            step_um: 0.5,
            period_s: 2.0,
        };
        assert_eq!(s.validate().map_err(|_| ()), Ok(()));
        assert_eq!(s.z_um(0.0), 1.0);
        assert_eq!(s.z_um(0.999), 1.0);
        assert_eq!(s.z_um(1.0), 1.5);
        assert_eq!(s.z_um(2.0), 1.0);
        assert_eq!(s.z_um(f64::NAN), 1.0);
    }

    #[test]
    fn a_random_walk_is_seeded_bounded_and_continuous() {
        let d = Trajectory::Drift {
            base: Box::new(Trajectory::sine(1.0, 0.5, 5.0).unwrap()),
            rate_um_per_s: 1.0,
        };
        assert!((d.z_um(1.25) - (1.5 + 1.25)).abs() < 1e-12);
        assert_eq!(d.z_um(f64::NAN), 1.0);
        let a = RandomWalk::new(49.0, 0.2, 0.01, (46.0, 52.0), 10.0, 3).unwrap();
        let b = RandomWalk::new(49.0, 0.2, 0.01, (46.0, 52.0), 10.0, 3).unwrap();
        let c = RandomWalk::new(49.0, 0.2, 0.01, (46.0, 52.0), 10.0, 4).unwrap();
        assert_eq!(a, b);
        assert_ne!(a, c);
        let tr = Trajectory::RandomWalk(a);
        let mut prev = tr.z_um(0.0);
        for k in 1..2000 {
            let z = tr.z_um(k as f64 * 0.005);
            assert!((46.0..=52.0).contains(&z));
            assert!((z - prev).abs() < 1.5);
            prev = z;
        }
        assert!(RandomWalk::new(53.0, 0.2, 0.01, (46.0, 52.0), 1.0, 1).is_err());
    }

    #[test]
    fn defocus_follows_the_design_convention() {
        // Object 2 um above its mount, stage at +1, focal plane at 2.5: 0.5 um beyond.
        assert_eq!(defocus_um(2.0, 1.0, 2.5), 0.5);
    }
}
