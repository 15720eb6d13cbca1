//! Paper 2's glass micropipette, tilted into the sample.
//!
//! Paper 2 images a glass injection micropipette (as used for ICSI) held by a Sutter
//! MP-285 under a 4x / NA 0.13 objective, and moves it in z: its Fig. 4 shows that the
//! part of the pipette in focus moves along it as the focus moves, so whole-image focus
//! measures peak where the wide body is in focus, not the tip. The geometry here is a
//! pulled borosilicate capillary: a hollow cone whose inner-to-outer radius ratio stays
//! that of the capillary, entering the sample at an angle.

use crate::camera::config::in_range;
use crate::camera::error::CameraError;
use crate::camera::geometry::{mul, rot_y, rot_z, Body, Material, Part, Shape, Slicing};

/// The pipette's geometry and pose. Default:
/// - tip opening: outer radius 0.75 um, inner radius 0.5 um (a ~1 um opening);
/// - taper: the outer radius grows at 2.5 degrees half-angle (to ~10 um diameter 100 um
///   from the tip and ~80 um at 900 um), the inner radius in proportion (ratio 2/3);
/// - 3 mm long, so it leaves the 1.3 mm field;
/// - tilted 35 degrees to the sample plane (injection pipettes are mounted at 30-45
///   degrees), body rising away from the objective towards +x (yaw 0), tip 300 um left
///   of the field centre;
/// - 20 um slices (a third of the 4x depth of field: the images of a layer focused
///   +-10 um apart barely differ at a 60 um depth of field, and the hat-weighted screens
///   interpolate between them), 3 x 3 sub-pixels.
///
/// Reference plane: the centre of the tip opening, so defocus is the tip's defocus.
#[derive(Debug, Clone, PartialEq)]
pub struct PipetteParams {
    /// Glass (default [`Material::BOROSILICATE`]).
    pub material: Material,
    /// Angle between the pipette axis and the sample plane, degrees, in [0, 80].
    pub tilt_deg: f64,
    /// Direction of the body in the image, degrees from +x towards +y.
    pub yaw_deg: f64,
    /// Tip position in the field (relative to its centre), um.
    pub tip_um: [f64; 2],
    /// Outer radius at the tip.
    pub tip_outer_radius_um: f64,
    /// Inner radius at the tip (< outer).
    pub tip_inner_radius_um: f64,
    /// Half-angle of the outer taper, degrees.
    pub taper_deg: f64,
    /// Length from the tip.
    pub length_um: f64,
    /// How to slice it.
    pub slicing: Slicing,
}

impl Default for PipetteParams {
    fn default() -> Self {
        Self {
            material: Material::BOROSILICATE,
            tilt_deg: 35.0,
            yaw_deg: 0.0,
            tip_um: [-300.0, 0.0],
            tip_outer_radius_um: 0.75,
            tip_inner_radius_um: 0.5,
            taper_deg: 2.5,
            length_um: 3000.0,
            slicing: Slicing {
                slice_um: 20.0,
                xy_supersample: 3,
            },
        }
    }
}

impl PipetteParams {
    pub(crate) fn pipette(&self) -> Result<Body, CameraError> {
        in_range(
            "pipette.tilt_deg",
            self.tilt_deg,
            0.0,
            80.0,
            "in [0, 80] degrees",
        )?;
        in_range("pipette.yaw_deg", self.yaw_deg, -1e6, 1e6, "finite")?;
        for v in self.tip_um {
            in_range("pipette.tip_um", v, -1e4, 1e4, "finite, within 10 mm")?;
        }
        // The tube's local z (its axis, narrow end at 0) is turned up by the tilt from
        // +x, then yawed: axis = (cos t cos y, cos t sin y, sin t).
        let rotation = mul(
            &rot_z(self.yaw_deg.to_radians()),
            &rot_y(std::f64::consts::FRAC_PI_2 - self.tilt_deg.to_radians()),
        );
        Ok(Body {
            material: self.material,
            parts: vec![Part::rotated(
                Shape::Tube {
                    length_um: self.length_um,
                    outer_radius_um: self.tip_outer_radius_um,
                    inner_radius_um: self.tip_inner_radius_um,
                    taper_deg: self.taper_deg,
                },
                rotation,
                [self.tip_um[0], self.tip_um[1], 0.0],
            )],
            slicing: self.slicing,
        })
    }
}
