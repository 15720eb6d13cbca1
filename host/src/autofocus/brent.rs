//! `brent`: Brent's method (golden section with parabolic steps; Brent 1973, ch. 5) on
//! the focus score over `[z0 - range/2, z0 + range/2]`, starting at `z0`, until the
//! bracket is within the tolerance; then a move to the best position seen (after
//! Micro-Manager's OughtaFocus: range 10 um, tolerance 1 um).
//!
//! Its own rule (`converged`): the bracket shrank to the tolerance away from the interval's
//! ends (a best position within the tolerance of an end may be a peak beyond it). With a
//! depth model the run is verified and, where the model cannot see, widened as `zstack`'s.

use serde_json::json;

use super::{positive, AutofocusError, Focuser, Outcome};
use crate::camera::Camera;
use crate::stage::Stage;

/// The strategy's name.
pub const NAME: &str = "brent";

/// Options of `brent`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BrentOptions {
    /// Length of the search interval, centred on the start, um.
    pub range_um: f64,
    /// Absolute tolerance on the position, um.
    pub tolerance_um: f64,
    /// Most frames the search may take.
    pub max_frames: usize,
}

impl Default for BrentOptions {
    /// OughtaFocus's defaults: 10 um, 1 um; at most 100 frames.
    fn default() -> Self {
        BrentOptions {
            range_um: 10.0,
            tolerance_um: 1.0,
            max_frames: 100,
        }
    }
}

/// The result of [`maximise`].
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Maximum {
    /// Best position seen.
    pub x: f64,
    /// Its value.
    pub value: f64,
    /// Evaluations made.
    pub evaluations: usize,
    /// Whether the bracket shrank to the tolerance (else the evaluations ran out).
    pub converged: bool,
}

/// Maximises `f` on `[a, b]` from `start` (clamped into it) by Brent's method, with
/// tolerance `rel * |x| + abs` on `x`, in at most `max_eval` evaluations.
pub fn maximise<E>(
    mut f: impl FnMut(f64) -> Result<f64, E>,
    a: f64,
    b: f64,
    start: f64,
    rel: f64,
    abs: f64,
    max_eval: usize,
) -> Result<Maximum, E> {
    // Minimise g = -f, in the notation of Brent's `localmin`.
    const GOLDEN: f64 = 0.381_966_011_250_105_1; // (3 - sqrt 5) / 2
    let (mut a, mut b) = (a.min(b), a.max(b));
    let mut x = start.clamp(a, b);
    let mut fx = -f(x)?;
    let mut evaluations = 1;
    let (mut w, mut v, mut fw, mut fv) = (x, x, fx, fx);
    let (mut d, mut e) = (0.0f64, 0.0f64);
    let mut best = (x, fx);
    let mut converged = false;
    while evaluations < max_eval {
        let m = 0.5 * (a + b);
        let tol1 = rel * x.abs() + abs;
        let tol2 = 2.0 * tol1;
        if (x - m).abs() <= tol2 - 0.5 * (b - a) {
            converged = true;
            break;
        }
        let mut golden = true;
        if e.abs() > tol1 {
            // Try a parabola through x, w, v.
            let r = (x - w) * (fx - fv);
            let mut q = (x - v) * (fx - fw);
            let mut p = (x - v) * q - (x - w) * r;
            q = 2.0 * (q - r);
            if q > 0.0 {
                p = -p;
            } else {
                q = -q;
            }
            let e_prev = e;
            e = d;
            if p.abs() < (0.5 * q * e_prev).abs() && p > q * (a - x) && p < q * (b - x) {
                d = p / q;
                let u = x + d;
                // Not too near the ends.
                if u - a < tol2 || b - u < tol2 {
                    d = if x <= m { tol1 } else { -tol1 };
                }
                golden = false;
            }
        }
        if golden {
            e = if x < m { b - x } else { a - x };
            d = GOLDEN * e;
        }
        // Never evaluate closer than tol1 to x.
        let u = if d.abs() >= tol1 {
            x + d
        } else if d > 0.0 {
            x + tol1
        } else {
            x - tol1
        };
        let fu = -f(u)?;
        evaluations += 1;
        if fu < best.1 {
            best = (u, fu);
        }
        if fu <= fx {
            if u < x {
                b = x;
            } else {
                a = x;
            }
            (v, fv, w, fw, x, fx) = (w, fw, x, fx, u, fu);
        } else {
            if u < x {
                a = u;
            } else {
                b = u;
            }
            if fu <= fw || w == x {
                (v, fv, w, fw) = (w, fw, u, fu);
            } else if fu <= fv || v == x || v == w {
                (v, fv) = (u, fu);
            }
        }
    }
    Ok(Maximum {
        x: best.0,
        value: -best.1,
        evaluations,
        converged,
    })
}

/// Runs `brent` from the present position.
pub fn run<S: Stage + ?Sized, C: Camera + ?Sized>(
    f: Focuser<'_, S, C>,
    o: &BrentOptions,
) -> Result<Outcome, AutofocusError> {
    let range = positive("brent range_um", o.range_um)?;
    let tol = positive("brent tolerance_um", o.tolerance_um)?;
    if o.max_frames < 2 {
        return Err(AutofocusError::BadOption {
            name: "brent max_frames",
            value: o.max_frames as f64,
            need: "at least 2",
        });
    }
    f.run_passes(NAME, |f| pass(f, range, tol, o.max_frames))
}

/// One Brent search around the present position and the move to its best.
fn pass<S: Stage + ?Sized, C: Camera + ?Sized>(
    f: &mut Focuser<'_, S, C>,
    range: f64,
    tol: f64,
    max_frames: usize,
) -> Result<(bool, serde_json::Value), AutofocusError> {
    let z0 = f.position_um();
    let (lo, hi) = (z0 - range / 2.0, z0 + range / 2.0);
    f.check_span(&format!("brent over {range} um"), lo, hi)?;
    // OughtaFocus's relative tolerance is negligible next to its absolute one.
    let m = maximise(|z| f.score_at(z), lo, hi, z0, 1e-9, tol, max_frames)?;
    f.move_to(m.x)?;
    let interior = m.x - lo > tol && hi - m.x > tol;
    Ok((
        m.converged && interior,
        json!({"evaluations": m.evaluations, "best_um": m.x, "best_score": m.value,
               "bracket_converged": m.converged, "interior": interior,
               "range_um": range, "tolerance_um": tol}),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn brent_finds_the_peak_of_a_parabola_within_the_tolerance() {
        let mut calls = 0;
        let m = maximise(
            |x: f64| -> Result<f64, ()> {
                calls += 1;
                Ok(5.0 - (x - 51.3).powi(2))
            },
            45.0,
            55.0,
            50.0,
            1e-9,
            0.01,
            100,
        )
        .unwrap();
        assert!(m.converged);
        assert!((m.x - 51.3).abs() < 0.01, "{m:?}");
        assert_eq!(m.evaluations, calls);
        // A parabola is Brent's best case: a handful of evaluations.
        assert!(m.evaluations <= 10, "{m:?}");
    }

    #[test]
    fn brent_stops_at_max_eval_and_reports_it() {
        let m = maximise(
            |x: f64| -> Result<f64, ()> { Ok(-(x - 1.0).abs().sqrt()) },
            -10.0,
            10.0,
            -9.0,
            0.0,
            1e-9,
            5,
        )
        .unwrap();
        assert!(!m.converged);
        assert_eq!(m.evaluations, 5);
    }

    #[test]
    fn brent_passes_errors_through() {
        let r = maximise(|_| Err::<f64, &str>("camera"), 0.0, 1.0, 0.5, 0.0, 0.1, 10);
        assert_eq!(r, Err("camera"));
    }
}
