//! `coarse-fine`: a coarse hill climb from the start, then a fine one from the best
//! coarse position (after Micro-Manager's JAF: 2 um x 3, then 0.2 um x 11).
//!
//! Each pass scores its centre, then steps up (+z) while the score rises, at most
//! `steps` steps; if the first step up did not rise it steps down the same way. It stops
//! a direction at the first fall (the early stop), and ends at the best position seen.
//!
//! Its own rule (`converged`): the fine pass's best was bracketed, a lower score seen on
//! both sides of it (a best at the end of a pass's steps may be a slope, not a peak). With a
//! depth model the run is verified and, where the model cannot see, widened as `zstack`'s.

use serde_json::json;

use super::{positive, AutofocusError, Focuser, Outcome};
use crate::camera::Camera;
use crate::stage::Stage;

/// The strategy's name.
pub const NAME: &str = "coarse-fine";

/// Options of `coarse-fine`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CoarseFineOptions {
    /// Coarse step, um.
    pub coarse_step_um: f64,
    /// Most coarse steps in each direction.
    pub coarse_steps: usize,
    /// Fine step, um.
    pub fine_step_um: f64,
    /// Most fine steps in each direction.
    pub fine_steps: usize,
}

impl Default for CoarseFineOptions {
    /// JAF's: 2 um x 3, then 0.2 um x 11.
    fn default() -> Self {
        CoarseFineOptions {
            coarse_step_um: 2.0,
            coarse_steps: 3,
            fine_step_um: 0.2,
            fine_steps: 11,
        }
    }
}

/// One pass: the best (position, score) found climbing from `centre`, whose score is
/// `centre_score` if already known, and whether a lower score was seen on both sides of it.
fn climb<S: Stage + ?Sized, C: Camera + ?Sized>(
    f: &mut Focuser<'_, S, C>,
    centre: f64,
    centre_score: Option<f64>,
    step: f64,
    steps: usize,
) -> Result<((f64, f64), bool), AutofocusError> {
    let s0 = match centre_score {
        Some(s) => s,
        None => f.score_at(centre)?,
    };
    let mut best = (centre, s0);
    let mut seen = vec![(centre, s0)];
    for dir in [1.0, -1.0] {
        let mut last = s0;
        for k in 1..=steps {
            let z = centre + dir * step * k as f64;
            let s = f.score_at(z)?;
            seen.push((z, s));
            if s > best.1 {
                best = (z, s);
            }
            if s <= last {
                break;
            }
            last = s;
        }
        if best.0 != centre {
            // The peak lies up this way: no need to look the other way.
            break;
        }
    }
    let lower = |side: f64| {
        seen.iter()
            .any(|&(z, s)| (z - best.0) * side > 0.0 && s < best.1)
    };
    Ok((best, lower(1.0) && lower(-1.0)))
}

/// Runs `coarse-fine` from the present position.
pub fn run<S: Stage + ?Sized, C: Camera + ?Sized>(
    f: Focuser<'_, S, C>,
    o: &CoarseFineOptions,
) -> Result<Outcome, AutofocusError> {
    let coarse = positive("coarse-fine coarse_step_um", o.coarse_step_um)?;
    let fine = positive("coarse-fine fine_step_um", o.fine_step_um)?;
    f.run_passes(NAME, |f| pass(f, coarse, fine, o))
}

/// One coarse and one fine climb from the present position, and the move to the best.
fn pass<S: Stage + ?Sized, C: Camera + ?Sized>(
    f: &mut Focuser<'_, S, C>,
    coarse: f64,
    fine: f64,
    o: &CoarseFineOptions,
) -> Result<(bool, serde_json::Value), AutofocusError> {
    let z0 = f.position_um();
    let reach = coarse * o.coarse_steps as f64 + fine * o.fine_steps as f64;
    f.check_span(
        &format!("coarse-fine (+-{reach} um)"),
        z0 - reach,
        z0 + reach,
    )?;
    let frames0 = f.frames();
    let ((zc, sc), _) = climb(f, z0, None, coarse, o.coarse_steps)?;
    let coarse_frames = f.frames() - frames0;
    let ((zf, sf), bracketed) = climb(f, zc, Some(sc), fine, o.fine_steps)?;
    f.move_to(zf)?;
    Ok((
        bracketed,
        json!({"coarse_best_um": zc, "coarse_frames": coarse_frames, "best_um": zf,
               "best_score": sf, "bracketed": bracketed}),
    ))
}
