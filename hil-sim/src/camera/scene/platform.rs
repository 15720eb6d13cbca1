//! Paper 1's static microplatforms A and B.
//!
//! The paper shows them only as CAD renderings (Fig. 1) printed in IP-L 780 on a glass
//! substrate in water; the layouts below are ours, chosen to match what the paper says
//! matters for depth estimation: a few um to ~10 um tall, with features at several
//! heights so that a different part is sharp at each focal plane, and the two
//! platforms different in layout. Both fit the 16.6 um field of the 100x ROI.

use super::{check_offset, shifted};
use crate::camera::error::CameraError;
use crate::camera::geometry::{Body, Material, Part, Shape, Slicing};

/// Parameters shared by both platforms.
#[derive(Debug, Clone, PartialEq)]
pub struct PlatformParams {
    /// Photoresist (default [`Material::IP_L_780`]).
    pub material: Material,
    /// Lateral position of the platform's centre in the field, um.
    pub offset_um: [f64; 2],
    /// Default: 0.25 um slices (half the 100x depth of field), 2 x 2 sub-pixels.
    pub slicing: Slicing,
}

impl Default for PlatformParams {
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

impl PlatformParams {
    /// Platform A, reference plane = top of the base plate (z = 0):
    /// - base plate 12 x 12 x 1.5 um, z in [-1.5, 0];
    /// - four corner pillars, radius 0.75 um at (+-3.75, +-3.75) um, 1, 2, 3 and 4 um
    ///   tall (counter-clockwise from (+, +));
    /// - a stepped pyramid in the middle: 4 x 4, 2.5 x 2.5 and 1.2 x 1.2 um squares,
    ///   1 um each, tops at z = 1, 2, 3 um;
    /// - a spire on top, radius 0.4 um, from z = 3 to 8 um.
    ///
    /// Total height 9.5 um (z in [-1.5, 8]).
    pub(crate) fn platform_a(&self) -> Result<Body, CameraError> {
        check_offset(self.offset_um)?;
        let mut parts = vec![Part::at(
            Shape::Cuboid {
                size_um: [12.0, 12.0, 1.5],
            },
            [0.0, 0.0, -0.75],
        )];
        let corners = [(3.75, 3.75), (-3.75, 3.75), (-3.75, -3.75), (3.75, -3.75)];
        for (k, (x, y)) in corners.into_iter().enumerate() {
            parts.push(Part::at(
                Shape::Cylinder {
                    radius_um: 0.75,
                    height_um: 1.0 + k as f64,
                },
                [x, y, 0.0],
            ));
        }
        for (k, side) in [4.0, 2.5, 1.2].into_iter().enumerate() {
            parts.push(Part::at(
                Shape::Cuboid {
                    size_um: [side, side, 1.0],
                },
                [0.0, 0.0, k as f64 + 0.5],
            ));
        }
        parts.push(Part::at(
            Shape::Cylinder {
                radius_um: 0.4,
                height_um: 5.0,
            },
            [0.0, 0.0, 3.0],
        ));
        Ok(shifted(
            Body {
                material: self.material,
                parts,
                slicing: self.slicing,
            },
            self.offset_um,
        ))
    }

    /// Platform B, reference plane = top of the base disc (z = 0):
    /// - base disc, radius 6.5 um, z in [-1, 0];
    /// - a ring wall, outer radius 6, inner radius 5, 2.5 um tall;
    /// - three bars 1 x 6 um (long along y) at x = -2.5, 0, +2.5 um, 1.5, 3 and 4.5 um
    ///   tall;
    /// - a pillar, radius 0.6 um, at (-1.25, 3.8) um, 7 um tall.
    ///
    /// Total height 8 um (z in [-1, 7]).
    pub(crate) fn platform_b(&self) -> Result<Body, CameraError> {
        check_offset(self.offset_um)?;
        let mut parts = vec![
            Part::at(
                Shape::Cylinder {
                    radius_um: 6.5,
                    height_um: 1.0,
                },
                [0.0, 0.0, -1.0],
            ),
            Part::at(
                Shape::Tube {
                    length_um: 2.5,
                    outer_radius_um: 6.0,
                    inner_radius_um: 5.0,
                    taper_deg: 0.0,
                },
                [0.0, 0.0, 0.0],
            ),
        ];
        for (k, x) in [-2.5, 0.0, 2.5].into_iter().enumerate() {
            let h = 1.5 * (k + 1) as f64;
            parts.push(Part::at(
                Shape::Cuboid {
                    size_um: [1.0, 6.0, h],
                },
                [x, 0.0, 0.5 * h],
            ));
        }
        parts.push(Part::at(
            Shape::Cylinder {
                radius_um: 0.6,
                height_um: 7.0,
            },
            [-1.25, 3.8, 0.0],
        ));
        Ok(shifted(
            Body {
                material: self.material,
                parts,
                slicing: self.slicing,
            },
            self.offset_um,
        ))
    }
}
