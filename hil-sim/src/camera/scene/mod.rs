//! The simulated scenes: what is under the objective, as a [`Body`] for a given pose.
//!
//! Owns the scene catalogue (names, parameter structs, documented geometries, the camera
//! preset each scene was imaged with) and the pose convention; knows nothing about how
//! light passes through a body. Every geometry is in micrometres with z pointing away
//! from the objective, and each body's local origin is its reference plane (defocus 0
//! puts the focal plane there): the top of the base for the platforms, the centre of
//! the body for the robots, the centre of the tip opening for the pipette.

mod pipette;
mod platform;
mod robot;

pub use pipette::PipetteParams;
pub use platform::PlatformParams;
pub use robot::RobotParams;

use super::config::CameraConfig;
use super::error::CameraError;
use super::geometry::{mul, rot_x, rot_y, rot_z, Body, Rotation};

/// Out-of-plane and planar orientation of a mobile microrobot (paper 1, Fig. 3: rotations
/// about the X, Y and Z axes are pitch, roll and yaw; Z is the optical axis). The robot
/// is first pitched about x, then rolled about y, then yawed about z, all about its
/// centre: `R = Rz(yaw) Ry(roll) Rx(pitch)`. Depth is not part of the pose: it is the
/// defocus passed to the renderer.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    /// Rotation about x, degrees, in [-90, 90].
    pub pitch_deg: f64,
    /// Rotation about y, degrees, in [-90, 90].
    pub roll_deg: f64,
    /// Rotation about the optical axis, degrees (any finite value).
    pub yaw_deg: f64,
}

impl Pose {
    /// Lying flat, unrotated.
    pub const FLAT: Self = Self {
        pitch_deg: 0.0,
        roll_deg: 0.0,
        yaw_deg: 0.0,
    };

    /// Checks the angles, naming the first bad one.
    pub fn validate(&self) -> Result<(), CameraError> {
        for (name, v) in [
            ("pose.pitch_deg", self.pitch_deg),
            ("pose.roll_deg", self.roll_deg),
        ] {
            if !(v.is_finite() && v.abs() <= 90.0) {
                return Err(CameraError::InvalidParameter {
                    name,
                    value: v,
                    expected: "in [-90, 90] degrees",
                });
            }
        }
        if !self.yaw_deg.is_finite() {
            return Err(CameraError::InvalidParameter {
                name: "pose.yaw_deg",
                value: self.yaw_deg,
                expected: "finite",
            });
        }
        Ok(())
    }

    /// `Rz(yaw) Ry(roll) Rx(pitch)`.
    pub fn rotation(&self) -> Rotation {
        mul(
            &rot_z(self.yaw_deg.to_radians()),
            &mul(
                &rot_y(self.roll_deg.to_radians()),
                &rot_x(self.pitch_deg.to_radians()),
            ),
        )
    }
}

/// A user-built scene: any body, imaged with the 100x preset unless the caller builds
/// its own camera.
#[derive(Debug, Clone, PartialEq)]
pub struct CustomScene {
    /// The object, in its reference frame.
    pub body: Body,
    /// Whether a pose rotates the body about its origin (otherwise a pose is an error).
    pub takes_pose: bool,
}

/// One of the simulated scenes, with its parameters.
#[derive(Debug, Clone, PartialEq)]
pub enum Scene {
    /// Static microplatform A (paper 1), see [`PlatformParams`].
    PlatformA(PlatformParams),
    /// Static microplatform B (paper 1), see [`PlatformParams`].
    PlatformB(PlatformParams),
    /// Four-arm mobile microrobot A (paper 1), see [`RobotParams`].
    RobotA(RobotParams),
    /// Two-arm mobile microrobot B (paper 1), see [`RobotParams`].
    RobotB(RobotParams),
    /// Tilted glass micropipette (paper 2), see [`PipetteParams`].
    Pipette(PipetteParams),
    /// Anything else.
    Custom(CustomScene),
}

impl Scene {
    /// The names [`Scene::by_name`] accepts.
    pub const NAMES: [&'static str; 5] =
        ["platform-a", "platform-b", "robot-a", "robot-b", "pipette"];

    /// The named scene with its default parameters.
    pub fn by_name(name: &str) -> Result<Self, CameraError> {
        Ok(match name {
            "platform-a" => Self::PlatformA(PlatformParams::default()),
            "platform-b" => Self::PlatformB(PlatformParams::default()),
            "robot-a" => Self::RobotA(RobotParams::default()),
            "robot-b" => Self::RobotB(RobotParams::default()),
            "pipette" => Self::Pipette(PipetteParams::default()),
            other => {
                return Err(CameraError::UnknownScene {
                    name: other.to_owned(),
                    valid: "platform-a, platform-b, robot-a, robot-b, pipette",
                })
            }
        })
    }

    /// The scene's name (`custom` for [`Scene::Custom`]).
    pub fn name(&self) -> &'static str {
        match self {
            Self::PlatformA(_) => "platform-a",
            Self::PlatformB(_) => "platform-b",
            Self::RobotA(_) => "robot-a",
            Self::RobotB(_) => "robot-b",
            Self::Pipette(_) => "pipette",
            Self::Custom(_) => "custom",
        }
    }

    /// The camera the scene was imaged with: 100x / NA 1.3 oil for paper 1's objects,
    /// 4x / NA 0.13 air for paper 2's pipette.
    pub fn camera_config(&self) -> CameraConfig {
        match self {
            Self::Pipette(_) => CameraConfig::air_4x(),
            _ => CameraConfig::oil_100x(),
        }
    }

    /// Whether [`Scene::body`] and the renderer take a pose.
    pub fn takes_pose(&self) -> bool {
        match self {
            Self::RobotA(_) | Self::RobotB(_) => true,
            Self::Custom(c) => c.takes_pose,
            _ => false,
        }
    }

    /// The object for `pose` (`None` is [`Pose::FLAT`] for scenes that take a pose).
    pub fn body(&self, pose: Option<Pose>) -> Result<Body, CameraError> {
        if let Some(p) = pose {
            if !self.takes_pose() {
                return Err(CameraError::PoseNotSupported { scene: self.name() });
            }
            p.validate()?;
        }
        let pose = pose.unwrap_or(Pose::FLAT);
        let body = match self {
            Self::PlatformA(p) => p.platform_a()?,
            Self::PlatformB(p) => p.platform_b()?,
            Self::RobotA(p) => p.robot_a(&pose)?,
            Self::RobotB(p) => p.robot_b(&pose)?,
            Self::Pipette(p) => p.pipette()?,
            Self::Custom(c) => {
                if c.takes_pose {
                    c.body.transformed(&pose.rotation())
                } else {
                    c.body.clone()
                }
            }
        };
        body.validate()?;
        Ok(body)
    }
}

/// Moves every part of `body` by `(dx, dy)` in the sample plane.
fn shifted(mut body: Body, offset_um: [f64; 2]) -> Body {
    for part in &mut body.parts {
        part.offset_um[0] += offset_um[0];
        part.offset_um[1] += offset_um[1];
    }
    body
}

fn check_offset(offset_um: [f64; 2]) -> Result<(), CameraError> {
    for v in offset_um {
        super::config::in_range("scene.offset_um", v, -1e4, 1e4, "finite, within 10 mm")?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_name_round_trips_and_bad_names_list_the_valid_ones() {
        for name in Scene::NAMES {
            let s = Scene::by_name(name).unwrap();
            assert_eq!(s.name(), name);
            let body = s.body(None).unwrap();
            assert!(!body.parts.is_empty());
        }
        let e = Scene::by_name("platform-c").unwrap_err();
        assert!(
            e.to_string()
                .contains("platform-a, platform-b, robot-a, robot-b, pipette"),
            "{e}"
        );
    }

    #[test]
    fn poses_go_only_to_robots_and_are_checked() {
        let p = Scene::by_name("platform-a").unwrap();
        assert_eq!(
            p.body(Some(Pose::FLAT)),
            Err(CameraError::PoseNotSupported {
                scene: "platform-a"
            })
        );
        let r = Scene::by_name("robot-a").unwrap();
        let bad = Pose {
            pitch_deg: 120.0,
            ..Pose::FLAT
        };
        assert!(r.body(Some(bad)).is_err());
        let tilted = Pose {
            pitch_deg: 30.0,
            ..Pose::FLAT
        };
        let (lo, hi) = r.body(Some(tilted)).unwrap().z_range().unwrap();
        let (flo, fhi) = r.body(None).unwrap().z_range().unwrap();
        assert!(
            hi - lo > 2.0 * (fhi - flo),
            "pitching spreads the robot in z"
        );
    }
}
