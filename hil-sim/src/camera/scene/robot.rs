//! Paper 1's mobile microrobots: A with four arms, B with two.
//!
//! The paper shows them only as CAD renderings (Fig. 1, Fig. 3) printed in IP-L 780 and
//! handled with optical tweezers; the dimensions below are ours: a central body with
//! arms ending in spherical trapping handles, flat (pose 0) in the sample plane, about
//! 13 um across so that any yaw fits the 16.6 um field of the 100x ROI.

use super::{check_offset, shifted, Pose};
use crate::camera::error::CameraError;
use crate::camera::geometry::{rot_x, Body, Material, Part, Shape, Slicing};

/// Parameters shared by both robots.
#[derive(Debug, Clone, PartialEq)]
pub struct RobotParams {
    /// Photoresist (default [`Material::IP_L_780`]).
    pub material: Material,
    /// Lateral position of the robot's centre in the field, um.
    pub offset_um: [f64; 2],
    /// Default: 0.25 um slices, 2 x 2 sub-pixels.
    pub slicing: Slicing,
}

impl Default for RobotParams {
    fn default() -> Self {
        Self {
            material: Material::IP_L_780,
            offset_um: [0.0, 0.0],
            slicing: Slicing {
                slice_um: 0.25,
                xy_supersample: 2,
            },
        }
    }
}

impl RobotParams {
    /// Robot A (four arms), reference plane and rotation centre = the hub's centre:
    /// - hub: cylinder of radius 2 um, 1.5 um thick (z in [-0.75, 0.75]);
    /// - four arms along +-x and +-y, 1 x 1 um in section, from 1.5 to 5.5 um out;
    /// - four spherical handles, radius 0.9 um, centred 5.8 um out on each arm.
    ///
    /// Span 13.4 um; the pose rotates it about its centre.
    pub(crate) fn robot_a(&self, pose: &Pose) -> Result<Body, CameraError> {
        check_offset(self.offset_um)?;
        let mut parts = vec![Part::at(
            Shape::Cylinder {
                radius_um: 2.0,
                height_um: 1.5,
            },
            [0.0, 0.0, -0.75],
        )];
        for (ux, uy) in [(1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0)] {
            let size = if ux != 0.0 {
                [4.0, 1.0, 1.0]
            } else {
                [1.0, 4.0, 1.0]
            };
            parts.push(Part::at(
                Shape::Cuboid { size_um: size },
                [3.5 * ux, 3.5 * uy, 0.0],
            ));
            parts.push(Part::at(
                Shape::Sphere { radius_um: 0.9 },
                [5.8 * ux, 5.8 * uy, 0.0],
            ));
        }
        Ok(self.posed(parts, pose))
    }

    /// Robot B (two arms), reference plane and rotation centre = the body's centre:
    /// - body: 5 x 2.5 x 1.5 um box (long along x);
    /// - two arms along +-x, 0.8 x 0.8 um in section, from 2.5 to 5 um out;
    /// - two spherical handles, radius 1 um, centred 5.6 um out;
    /// - a conical pointer along +y from the body's edge, 3 um long, radius 0.7 um at
    ///   the body tapering to 0.2 um at its tip (y = 4.25 um): it breaks the two-fold
    ///   symmetry so that every yaw is distinguishable.
    ///
    /// Span 13.2 x 5.7 um.
    pub(crate) fn robot_b(&self, pose: &Pose) -> Result<Body, CameraError> {
        check_offset(self.offset_um)?;
        let mut parts = vec![Part::at(
            Shape::Cuboid {
                size_um: [5.0, 2.5, 1.5],
            },
            [0.0; 3],
        )];
        for ux in [1.0, -1.0] {
            parts.push(Part::at(
                Shape::Cuboid {
                    size_um: [2.5, 0.8, 0.8],
                },
                [3.75 * ux, 0.0, 0.0],
            ));
            parts.push(Part::at(
                Shape::Sphere { radius_um: 1.0 },
                [5.6 * ux, 0.0, 0.0],
            ));
        }
        // Local +z (the cone's narrow end at 0) turned to world -y, tip at y = 4.25.
        parts.push(Part::rotated(
            Shape::Tube {
                length_um: 3.0,
                outer_radius_um: 0.2,
                inner_radius_um: 0.0,
                taper_deg: (0.5f64 / 3.0).atan().to_degrees(),
            },
            rot_x(std::f64::consts::FRAC_PI_2),
            [0.0, 4.25, 0.0],
        ));
        Ok(self.posed(parts, pose))
    }

    fn posed(&self, parts: Vec<Part>, pose: &Pose) -> Body {
        let flat = Body {
            material: self.material,
            parts,
            slicing: self.slicing,
        };
        shifted(flat.transformed(&pose.rotation()), self.offset_um)
    }
}
