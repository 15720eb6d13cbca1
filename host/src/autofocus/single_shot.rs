//! `single-shot`: one frame, the GPR model's defocus `d`, one move by `-d` (defocus is
//! `z_object - z_focal_plane` and moving the piezo by `+x` moves the object by `+x`, so
//! `-d` cancels it), then one verifying frame. Only when the verifying frame's defocus
//! is still beyond the tolerance is there another move, at most `max_moves` in all.

use serde_json::json;

use super::{positive, AutofocusError, Camera, Focuser, Outcome};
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
    /// 0.05 um (three times the 4-feature model's cross-validated RMSE on platform-a),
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
    let mut converged = false;
    let mut last_estimate;
    loop {
        let obs = f.observe()?;
        let d = obs.step.estimate_um.ok_or(AutofocusError::NoModel(NAME))?;
        last_estimate = d;
        if d.abs() <= tol {
            converged = true;
            break;
        }
        if moves == o.max_moves {
            break;
        }
        f.move_to(corrected_position_um(f.position_um(), d))?;
        moves += 1;
    }
    f.finish(
        NAME,
        converged,
        json!({"moves": moves, "last_estimate_um": last_estimate, "tolerance_um": tol}),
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
