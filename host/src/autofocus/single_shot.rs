//! `single-shot`: one frame, the GPR model's defocus `d`, one move by `-d` (defocus is
//! `z_object - z_focal_plane` and moving the piezo by `+x` moves the object by `+x`, so
//! `-d` cancels it), then one verifying frame. Only when the verifying frame's defocus
//! is still beyond the tolerance is there another move, at most `max_moves` in all.
//!
//! Out of the model's calibration (issue 16) the estimate is not acted on: the run widens
//! its search ([`Focuser::search_for_range`]) until a frame is back in range, and goes on
//! from there; if none is, it stops where it is and reports that it cannot see focus.

use serde_json::json;

use super::{positive, AutofocusError, Focuser, Outcome};
use crate::camera::Camera;
use crate::stage::Stage;

/// The strategy's name.
pub const NAME: &str = "single-shot";

/// Options of `single-shot`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SingleShotOptions {
    /// A frame whose estimated |defocus| is at most this is in focus, um.
    pub tolerance_um: f64,
    /// Most moves (each followed by a verifying frame).
    pub max_moves: usize,
}

impl Default for SingleShotOptions {
    /// 0.05 um (five times the nine-feature model's cross-validated RMSE on platform-a),
    /// at most 3 moves.
    fn default() -> Self {
        SingleShotOptions {
            tolerance_um: 0.05,
            max_moves: 3,
        }
    }
}

/// The move that cancels an estimated defocus: the new axis position.
pub fn corrected_position_um(position_um: f64, estimated_defocus_um: f64) -> f64 {
    position_um - estimated_defocus_um
}

/// Runs `single-shot` from the present position.
pub fn run<S: Stage + ?Sized, C: Camera + ?Sized>(
    mut f: Focuser<'_, S, C>,
    o: &SingleShotOptions,
) -> Result<Outcome, AutofocusError> {
    let tol = positive("single-shot tolerance_um", o.tolerance_um)?;
    f.estimator(NAME)?;
    let mut moves = 0;
    let mut searches = 0;
    let mut converged = false;
    let mut last_estimate = None;
    let mut obs = f.observe()?;
    loop {
        if obs.step.in_range != Some(true) {
            // Never act on an estimate the model cannot vouch for. Two searches at most:
            // a second one means the first move left the calibration again.
            if searches == 2 {
                f.set_blind(super::Blind::LostSight { frames: 1 });
                break;
            }
            searches += 1;
            match f.search_for_range(f.position_um())? {
                Some(found) => obs = found,
                None => break,
            }
        }
        let d = obs.step.estimate_um.ok_or(AutofocusError::NoModel(NAME))?;
        last_estimate = Some(d);
        if d.abs() <= tol {
            converged = true;
            break;
        }
        if moves == o.max_moves {
            break;
        }
        f.move_to(corrected_position_um(f.position_um(), d))?;
        moves += 1;
        obs = f.observe()?;
    }
    f.finish(
        NAME,
        converged,
        json!({"moves": moves, "searches": searches, "last_estimate_um": last_estimate,
               "tolerance_um": tol}),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_object_beyond_the_focal_plane_is_brought_back_toward_the_objective() {
        // Object 2 um beyond the focal plane (defocus +2): the piezo goes down by 2 um.
        assert_eq!(corrected_position_um(50.0, 2.0), 48.0);
        assert_eq!(corrected_position_um(50.0, -1.5), 51.5);
    }
}
