//! Bounded quasi-Newton minimisation (L-BFGS with projection onto a box) and
//! deterministic multi-start, for the log-hyperparameters of the GP.
//!
//! The method: the search direction is the two-loop L-BFGS product with the
//! components pinned at a bound removed (a variable at its lower bound whose
//! gradient pushes it lower stays put); the step follows the projected path
//! `P(x + t d)` with a backtracking Armijo line search (quadratic
//! interpolation, a quarter step where the objective is undefined). Curvature
//! pairs enter the memory only when `s.y > 0`. Stopping mirrors SciPy's
//! L-BFGS-B: the projected gradient `P(x - g) - x` below `gradient_tol` in the
//! max norm, or a relative decrease of `f` below `relative_f_tol`.
//!
//! A line search needs only values; the gradient is asked for once per
//! accepted step, which for the GP saves the `O(n^3)` inverse on rejected
//! trial points. This module knows nothing about Gaussian processes.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

use crate::rng::SplitMix64;

/// A function to minimise.
pub trait Objective {
    /// `f(x)`, or `None` where it is undefined (the optimiser then steps back).
    fn value(&mut self, x: &[f64]) -> Option<f64>;
    /// The gradient at the point of the last `value` call that returned
    /// `Some`, written to `g`.
    fn gradient(&mut self, g: &mut [f64]);
}

/// Options of [`minimise`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LbfgsOptions {
    /// Number of curvature pairs kept.
    pub memory: usize,
    /// Maximum number of iterations (accepted steps).
    pub max_iterations: usize,
    /// Maximum number of function evaluations.
    pub max_evaluations: usize,
    /// Stop when the max norm of the projected gradient is below this.
    pub gradient_tol: f64,
    /// Stop when `(f_k - f_k+1) / max(|f_k|, |f_k+1|, 1)` is below this.
    pub relative_f_tol: f64,
    /// Largest change of any coordinate in one step (log units for the GP).
    pub max_step: f64,
}

impl Default for LbfgsOptions {
    fn default() -> Self {
        Self {
            memory: 10,
            max_iterations: 200,
            max_evaluations: 400,
            gradient_tol: 1e-5,
            // SciPy's L-BFGS-B default (factr = 1e7 times machine epsilon).
            relative_f_tol: 1e7 * f64::EPSILON,
            max_step: 3.0,
        }
    }
}

/// Why [`minimise`] stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StopReason {
    /// Projected gradient small enough.
    Gradient,
    /// Relative decrease of the objective small enough.
    FunctionChange,
    /// No step along the search direction decreased the objective.
    LineSearch,
    /// Iteration limit reached.
    MaxIterations,
    /// Evaluation limit reached.
    MaxEvaluations,
}

/// The result of one minimisation.
#[derive(Debug, Clone, PartialEq)]
pub struct Minimum {
    /// Where it stopped (inside the bounds).
    pub x: Vec<f64>,
    /// The objective there.
    pub f: f64,
    /// Accepted steps.
    pub iterations: usize,
    /// Function evaluations (gradients included in none of them).
    pub evaluations: usize,
    /// Gradient evaluations.
    pub gradient_evaluations: usize,
    /// Why it stopped.
    pub stop: StopReason,
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

fn inf_norm(a: &[f64]) -> f64 {
    a.iter().fold(0.0, |m, v| m.max(v.abs()))
}

/// Minimises `obj` over the box `[lo, hi]` from `x0` (clamped into the box).
///
/// Returns `None` when the objective is undefined at the start.
pub fn minimise<O: Objective + ?Sized>(
    obj: &mut O,
    x0: &[f64],
    lo: &[f64],
    hi: &[f64],
    opts: &LbfgsOptions,
) -> Option<Minimum> {
    let p = x0.len();
    let project = |x: &mut [f64]| {
        for i in 0..x.len() {
            x[i] = x[i].clamp(lo[i], hi[i]);
        }
    };
    let mut x = x0.to_vec();
    project(&mut x);
    let mut f = obj.value(&x)?;
    let mut g = vec![0.0; p];
    obj.gradient(&mut g);
    let (mut evaluations, mut gradient_evaluations) = (1usize, 1usize);

    let mut s_mem: Vec<Vec<f64>> = Vec::new();
    let mut y_mem: Vec<Vec<f64>> = Vec::new();
    let mut rho: Vec<f64> = Vec::new();
    let mut d = vec![0.0; p];
    let mut q = vec![0.0; p];
    let mut x_new = vec![0.0; p];
    let mut g_new = vec![0.0; p];
    let mut alpha = vec![0.0; opts.memory.max(1)];

    let projected_gradient_norm = |x: &[f64], g: &[f64]| -> f64 {
        (0..x.len())
            .map(|i| ((x[i] - g[i]).clamp(lo[i], hi[i]) - x[i]).abs())
            .fold(0.0, f64::max)
    };

    let mut iterations = 0;
    let stop = loop {
        if projected_gradient_norm(&x, &g) <= opts.gradient_tol {
            break StopReason::Gradient;
        }
        if iterations >= opts.max_iterations {
            break StopReason::MaxIterations;
        }
        if evaluations >= opts.max_evaluations {
            break StopReason::MaxEvaluations;
        }
        // Variables held at a bound by the gradient do not move this step.
        let active: Vec<bool> = (0..p)
            .map(|i| (x[i] <= lo[i] && g[i] > 0.0) || (x[i] >= hi[i] && g[i] < 0.0))
            .collect();
        let mut accepted = false;
        // Try the quasi-Newton direction; if its line search fails, forget the
        // memory and try steepest descent once.
        for attempt in 0..2 {
            for i in 0..p {
                q[i] = if active[i] { 0.0 } else { g[i] };
            }
            // Two-loop recursion: d = -H q.
            let m = s_mem.len();
            for k in (0..m).rev() {
                alpha[k] = rho[k] * dot(&s_mem[k], &q);
                for i in 0..p {
                    q[i] -= alpha[k] * y_mem[k][i];
                }
            }
            let gamma = if m > 0 {
                dot(&s_mem[m - 1], &y_mem[m - 1]) / dot(&y_mem[m - 1], &y_mem[m - 1])
            } else {
                1.0
            };
            for v in q.iter_mut() {
                *v *= gamma;
            }
            for k in 0..m {
                let beta = rho[k] * dot(&y_mem[k], &q);
                for i in 0..p {
                    q[i] += s_mem[k][i] * (alpha[k] - beta);
                }
            }
            for i in 0..p {
                d[i] = if active[i] { 0.0 } else { -q[i] };
            }
            if m > 0 && dot(&g, &d) >= 0.0 {
                // Not a descent direction: the memory is stale.
                s_mem.clear();
                y_mem.clear();
                rho.clear();
                for i in 0..p {
                    d[i] = if active[i] { 0.0 } else { -g[i] };
                }
            }
            let dnorm = inf_norm(&d);
            if dnorm == 0.0 {
                break;
            }
            let mut t = if s_mem.is_empty() {
                1.0 / dot(&d, &d).sqrt().max(1.0)
            } else {
                1.0
            };
            t = t.min(opts.max_step / dnorm);
            for _ in 0..40 {
                if evaluations >= opts.max_evaluations {
                    break;
                }
                for i in 0..p {
                    x_new[i] = x[i] + t * d[i];
                }
                project(&mut x_new);
                let mut step = 0.0f64;
                let mut slope = 0.0;
                for i in 0..p {
                    let si = x_new[i] - x[i];
                    step = step.max(si.abs());
                    slope += g[i] * si;
                }
                if step < 1e-14 {
                    break;
                }
                evaluations += 1;
                match obj.value(&x_new) {
                    None => t *= 0.25,
                    Some(f_new) if f_new <= f + 1e-4 * slope => {
                        obj.gradient(&mut g_new);
                        gradient_evaluations += 1;
                        let mut s = vec![0.0; p];
                        let mut y = vec![0.0; p];
                        for i in 0..p {
                            s[i] = x_new[i] - x[i];
                            y[i] = g_new[i] - g[i];
                        }
                        let sy = dot(&s, &y);
                        if sy > 1e-10 * dot(&s, &s).sqrt() * dot(&y, &y).sqrt() {
                            if s_mem.len() == opts.memory.max(1) {
                                s_mem.remove(0);
                                y_mem.remove(0);
                                rho.remove(0);
                            }
                            s_mem.push(s);
                            y_mem.push(y);
                            rho.push(1.0 / sy);
                        }
                        let decrease = f - f_new;
                        let scale = f.abs().max(f_new.abs()).max(1.0);
                        x.copy_from_slice(&x_new);
                        g.copy_from_slice(&g_new);
                        f = f_new;
                        accepted = true;
                        if decrease <= opts.relative_f_tol * scale {
                            iterations += 1;
                            return Some(Minimum {
                                x,
                                f,
                                iterations,
                                evaluations,
                                gradient_evaluations,
                                stop: StopReason::FunctionChange,
                            });
                        }
                        break;
                    }
                    Some(f_new) => {
                        // Minimum of the quadratic through f, the slope and
                        // f_new, kept within [0.1, 0.5] of the current step.
                        let curv = f_new - f - slope;
                        let tau = if curv > 0.0 {
                            (-slope / (2.0 * curv)).clamp(0.1, 0.5)
                        } else {
                            0.5
                        };
                        t *= tau;
                    }
                }
            }
            if accepted {
                break;
            }
            if attempt == 0 && !s_mem.is_empty() {
                s_mem.clear();
                y_mem.clear();
                rho.clear();
                continue;
            }
            break;
        }
        if !accepted {
            break if evaluations >= opts.max_evaluations {
                StopReason::MaxEvaluations
            } else {
                StopReason::LineSearch
            };
        }
        iterations += 1;
    };
    Some(Minimum {
        x,
        f,
        iterations,
        evaluations,
        gradient_evaluations,
        stop,
    })
}

/// `count` starting points drawn uniformly in the box `[lo, hi]` (log units
/// for the GP) from a SplitMix64 stream seeded with `seed`.
pub fn random_starts(lo: &[f64], hi: &[f64], count: usize, seed: u64) -> Vec<Vec<f64>> {
    let mut rng = SplitMix64::new(seed);
    (0..count)
        .map(|_| {
            lo.iter()
                .zip(hi)
                .map(|(&l, &h)| l + (h - l) * rng.next_f64())
                .collect()
        })
        .collect()
}

/// Minimises from every start, on up to `threads` threads, each with its own
/// objective from `make`. The result for start `i` is at index `i` and does
/// not depend on the number of threads or their timing.
pub fn multi_start<O, F>(
    make: F,
    starts: &[Vec<f64>],
    lo: &[f64],
    hi: &[f64],
    opts: &LbfgsOptions,
    threads: usize,
) -> Vec<Option<Minimum>>
where
    O: Objective,
    F: Fn() -> O + Sync,
{
    let threads = threads.clamp(1, starts.len().max(1));
    let results: Mutex<Vec<Option<Minimum>>> = Mutex::new(vec![None; starts.len()]);
    let next = AtomicUsize::new(0);
    let work = || {
        let mut obj: Option<O> = None;
        loop {
            let i = next.fetch_add(1, Ordering::Relaxed);
            if i >= starts.len() {
                break;
            }
            let obj = obj.get_or_insert_with(&make);
            let r = minimise(obj, &starts[i], lo, hi, opts);
            if let Ok(mut all) = results.lock() {
                all[i] = r;
            }
        }
    };
    if threads == 1 {
        work();
    } else {
        std::thread::scope(|s| {
            for _ in 0..threads {
                s.spawn(work);
            }
        });
    }
    results.into_inner().unwrap_or_else(|e| e.into_inner())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Rosenbrock in `p` dimensions, with a hole where it is undefined.
    struct Rosen {
        last: Vec<f64>,
        hole: bool,
    }

    impl Objective for Rosen {
        fn value(&mut self, x: &[f64]) -> Option<f64> {
            if self.hole && x[0] > 1.5 {
                return None;
            }
            self.last = x.to_vec();
            Some(
                (0..x.len() - 1)
                    .map(|i| 100.0 * (x[i + 1] - x[i] * x[i]).powi(2) + (1.0 - x[i]).powi(2))
                    .sum(),
            )
        }
        fn gradient(&mut self, g: &mut [f64]) {
            let x = &self.last;
            g.fill(0.0);
            for i in 0..x.len() - 1 {
                let a = x[i + 1] - x[i] * x[i];
                g[i] += -400.0 * x[i] * a - 2.0 * (1.0 - x[i]);
                g[i + 1] += 200.0 * a;
            }
        }
    }

    fn rosen(hole: bool) -> Rosen {
        Rosen { last: vec![], hole }
    }

    #[test]
    fn finds_rosenbrock_minimum() {
        let lo = vec![-5.0; 4];
        let hi = vec![5.0; 4];
        let opts = LbfgsOptions {
            relative_f_tol: 0.0,
            gradient_tol: 1e-8,
            ..LbfgsOptions::default()
        };
        let m = minimise(&mut rosen(true), &[-1.2, 1.0, -1.2, 1.0], &lo, &hi, &opts).unwrap();
        for v in &m.x {
            assert!((v - 1.0).abs() < 1e-5, "{m:?}");
        }
        assert_eq!(m.stop, StopReason::Gradient);
    }

    #[test]
    fn respects_bounds_and_stops_on_an_active_bound() {
        // The unconstrained minimum (1, 1) lies outside x0 <= 0.5.
        let lo = vec![-2.0, -2.0];
        let hi = vec![0.5, 2.0];
        let opts = LbfgsOptions {
            relative_f_tol: 0.0,
            gradient_tol: 1e-9,
            ..LbfgsOptions::default()
        };
        let m = minimise(&mut rosen(false), &[-1.0, 1.0], &lo, &hi, &opts).unwrap();
        assert!((m.x[0] - 0.5).abs() < 1e-12, "{m:?}");
        assert!((m.x[1] - 0.25).abs() < 1e-6, "{m:?}");
    }

    #[test]
    fn undefined_start_gives_none() {
        assert!(minimise(
            &mut rosen(true),
            &[2.0, 0.0],
            &[-5.0; 2],
            &[5.0; 2],
            &LbfgsOptions::default()
        )
        .is_none());
    }

    #[test]
    fn multi_start_is_independent_of_threads() {
        let lo = vec![-2.0; 3];
        let hi = vec![2.0; 3];
        let starts = random_starts(&lo, &hi, 5, 11);
        assert_eq!(starts, random_starts(&lo, &hi, 5, 11));
        let opts = LbfgsOptions::default();
        let one = multi_start(|| rosen(false), &starts, &lo, &hi, &opts, 1);
        let two = multi_start(|| rosen(false), &starts, &lo, &hi, &opts, 2);
        assert_eq!(one, two);
        assert!(one.iter().all(|m| m.is_some()));
    }
}
