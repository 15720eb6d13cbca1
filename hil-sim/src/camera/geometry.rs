//! Solid geometry of the simulated objects: materials, primitive shapes, rigid placement.
//!
//! Owns "is this point inside the object" and "where in x-y can the object be within
//! this z range"; knows nothing about light. Lengths are micrometres, z points away from
//! the objective (DESIGN.md), and a body's local origin is its reference plane.

use super::config::{in_range, positive};
use super::error::CameraError;

/// An optical material: complex refractive index `index + i extinction`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Material {
    /// Real refractive index.
    pub index: f64,
    /// Extinction coefficient (imaginary index): the amplitude falls as
    /// `exp(-2 pi extinction path / lambda)`.
    pub extinction: f64,
}

impl Material {
    /// Nanoscribe IP-L 780 photoresist, n = 1.52 (paper 1). Its weak absorption in the
    /// visible is not in the paper: 1e-3 is an assumption (a 5 um pillar then absorbs
    /// about 11% of the light at 0.55 um).
    pub const IP_L_780: Self = Self {
        index: 1.52,
        extinction: 1e-3,
    };
    /// Borosilicate capillary glass, n ~ 1.47 (the brief; paper 2 does not state it),
    /// practically clear: extinction 1e-5 (assumed).
    pub const BOROSILICATE: Self = Self {
        index: 1.47,
        extinction: 1e-5,
    };

    pub(crate) fn validate(&self, name: &'static str) -> Result<(), CameraError> {
        in_range(name, self.index, 1.0, 3.0, "a refractive index in [1, 3]")?;
        in_range(name, self.extinction, 0.0, 10.0, "an extinction in [0, 10]")
    }
}

/// A primitive solid in its own frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Shape {
    /// A box centred on the origin with edge lengths `size_um` along x, y, z.
    Cuboid {
        /// Edge lengths along x, y, z.
        size_um: [f64; 3],
    },
    /// A solid cylinder on the z axis from z = 0 to z = `height_um`.
    Cylinder {
        /// Radius.
        radius_um: f64,
        /// Height.
        height_um: f64,
    },
    /// A ball centred on the origin.
    Sphere {
        /// Radius.
        radius_um: f64,
    },
    /// A hollow tapered tube on the z axis from z = 0 (the narrow end) to `length_um`:
    /// glass where `r_in(z) <= r <= r_out(z)`, `r_out(z) = outer_radius_um + z tan(taper)`,
    /// and the inner radius scales with the outer one (a pulled capillary keeps its
    /// inner-to-outer ratio). `taper_deg = 0` is a straight tube (a ring wall).
    Tube {
        /// Length along the axis.
        length_um: f64,
        /// Outer radius at z = 0.
        outer_radius_um: f64,
        /// Inner radius at z = 0 (< outer; 0 for a solid cone).
        inner_radius_um: f64,
        /// Half-angle of the outer taper, degrees.
        taper_deg: f64,
    },
    /// A smooth bump `0 <= z <= height exp(-r^2 / (2 sigma^2))`, cut at r = 4 sigma.
    GaussianBump {
        /// Peak height.
        height_um: f64,
        /// Lateral standard deviation.
        sigma_um: f64,
    },
}

impl Shape {
    fn validate(&self) -> Result<(), CameraError> {
        const LEN: &str = "a finite length > 0 um";
        match *self {
            Shape::Cuboid { size_um } => {
                for v in size_um {
                    positive("shape.cuboid.size_um", v, LEN)?;
                }
            }
            Shape::Cylinder {
                radius_um,
                height_um,
            } => {
                positive("shape.cylinder.radius_um", radius_um, LEN)?;
                positive("shape.cylinder.height_um", height_um, LEN)?;
            }
            Shape::Sphere { radius_um } => positive("shape.sphere.radius_um", radius_um, LEN)?,
            Shape::Tube {
                length_um,
                outer_radius_um,
                inner_radius_um,
                taper_deg,
            } => {
                positive("shape.tube.length_um", length_um, LEN)?;
                positive("shape.tube.outer_radius_um", outer_radius_um, LEN)?;
                if !(inner_radius_um.is_finite()
                    && inner_radius_um >= 0.0
                    && inner_radius_um < outer_radius_um)
                {
                    return Err(CameraError::InvalidParameter {
                        name: "shape.tube.inner_radius_um",
                        value: inner_radius_um,
                        expected: "in [0, outer_radius_um)",
                    });
                }
                in_range(
                    "shape.tube.taper_deg",
                    taper_deg,
                    0.0,
                    45.0,
                    "in [0, 45] degrees",
                )?;
            }
            Shape::GaussianBump {
                height_um,
                sigma_um,
            } => {
                positive("shape.bump.height_um", height_um, LEN)?;
                positive("shape.bump.sigma_um", sigma_um, LEN)?;
            }
        }
        Ok(())
    }

    /// Whether the local point is inside.
    fn contains(&self, p: [f64; 3]) -> bool {
        let [x, y, z] = p;
        match *self {
            Shape::Cuboid { size_um } => {
                x.abs() <= 0.5 * size_um[0]
                    && y.abs() <= 0.5 * size_um[1]
                    && z.abs() <= 0.5 * size_um[2]
            }
            Shape::Cylinder {
                radius_um,
                height_um,
            } => (0.0..=height_um).contains(&z) && x * x + y * y <= radius_um * radius_um,
            Shape::Sphere { radius_um } => x * x + y * y + z * z <= radius_um * radius_um,
            Shape::Tube {
                length_um,
                outer_radius_um,
                inner_radius_um,
                taper_deg,
            } => {
                if !(0.0..=length_um).contains(&z) {
                    return false;
                }
                let r_out = outer_radius_um + z * taper_deg.to_radians().tan();
                let r_in = inner_radius_um * r_out / outer_radius_um;
                let r2 = x * x + y * y;
                r2 <= r_out * r_out && r2 >= r_in * r_in
            }
            Shape::GaussianBump {
                height_um,
                sigma_um,
            } => {
                let r2 = x * x + y * y;
                z >= 0.0
                    && r2 <= 16.0 * sigma_um * sigma_um
                    && z <= height_um * (-r2 / (2.0 * sigma_um * sigma_um)).exp()
            }
        }
    }

    /// Appends the parameter intervals `t` where the local line `o + t d` (`|d| = 1`)
    /// is inside the shape.
    fn chord(
        &self,
        o: [f64; 3],
        d: [f64; 3],
        out: &mut Vec<(f64, f64)>,
        z_range: impl Fn() -> (f64, f64),
        contains: impl Fn([f64; 3]) -> bool,
    ) {
        match *self {
            Shape::Cuboid { size_um } => {
                let mut iv = (f64::NEG_INFINITY, f64::INFINITY);
                for a in 0..3 {
                    iv = intersect(
                        iv,
                        slab_param(o[a], d[a], -0.5 * size_um[a], 0.5 * size_um[a]),
                    );
                }
                push(out, iv);
            }
            Shape::Sphere { radius_um } => {
                let b = o[0] * d[0] + o[1] * d[1] + o[2] * d[2];
                let c = o[0] * o[0] + o[1] * o[1] + o[2] * o[2] - radius_um * radius_um;
                let disc = b * b - c;
                if disc > 0.0 {
                    let r = disc.sqrt();
                    push(out, (-b - r, -b + r));
                }
            }
            Shape::Cylinder {
                radius_um,
                height_um,
            } => {
                let z = slab_param(o[2], d[2], 0.0, height_um);
                for iv in cone_inside(o, d, radius_um, 0.0) {
                    push(out, intersect(iv, z));
                }
            }
            Shape::Tube {
                length_um,
                outer_radius_um,
                inner_radius_um,
                taper_deg,
            } => {
                let z = slab_param(o[2], d[2], 0.0, length_um);
                if z.1 <= z.0 {
                    return;
                }
                let k = taper_deg.to_radians().tan();
                let ratio = inner_radius_um / outer_radius_um;
                let outer: Vec<(f64, f64)> = cone_inside(o, d, outer_radius_um, k)
                    .into_iter()
                    .map(|iv| intersect(iv, z))
                    .filter(|iv| iv.1 > iv.0)
                    .collect();
                let inner: Vec<(f64, f64)> = if inner_radius_um > 0.0 {
                    cone_inside(o, d, inner_radius_um, k * ratio)
                        .into_iter()
                        .map(|iv| intersect(iv, z))
                        .filter(|iv| iv.1 > iv.0)
                        .collect()
                } else {
                    Vec::new()
                };
                for iv in outer {
                    subtract(iv, &inner, out);
                }
            }
            Shape::GaussianBump {
                height_um,
                sigma_um,
            } => {
                if d == [0.0, 0.0, 1.0] {
                    let r2 = o[0] * o[0] + o[1] * o[1];
                    if r2 <= 16.0 * sigma_um * sigma_um {
                        let top = height_um * (-r2 / (2.0 * sigma_um * sigma_um)).exp();
                        push(out, (-o[2], top - o[2]));
                    }
                } else {
                    // No closed form once rotated: sample the line over the part's z span.
                    const N: usize = 256;
                    let (lo, hi) = z_range();
                    let step = (hi - lo) / N as f64;
                    let mut run: Option<f64> = None;
                    for i in 0..=N {
                        let t = lo + (i as f64 + 0.5) * step;
                        let inside =
                            i < N && contains([o[0] + t * d[0], o[1] + t * d[1], o[2] + t * d[2]]);
                        match (inside, run) {
                            (true, None) => run = Some(t - 0.5 * step),
                            (false, Some(a)) => {
                                push(out, (a, t - 0.5 * step));
                                run = None;
                            }
                            _ => {}
                        }
                    }
                }
            }
        }
    }

    /// Local axis-aligned boxes covering the shape: one for compact shapes, a chain of
    /// segments for a long tube (so that a tilted tube gets tight per-slab bounds).
    fn local_boxes(&self) -> Vec<([f64; 3], [f64; 3])> {
        match *self {
            Shape::Cuboid { size_um } => {
                let h = size_um.map(|v| 0.5 * v);
                vec![([-h[0], -h[1], -h[2]], h)]
            }
            Shape::Cylinder {
                radius_um: r,
                height_um,
            } => vec![([-r, -r, 0.0], [r, r, height_um])],
            Shape::Sphere { radius_um: r } => vec![([-r, -r, -r], [r, r, r])],
            Shape::Tube {
                length_um,
                outer_radius_um,
                taper_deg,
                ..
            } => {
                const SEGMENTS: usize = 128;
                let tan = taper_deg.to_radians().tan();
                (0..SEGMENTS)
                    .map(|k| {
                        let z0 = length_um * k as f64 / SEGMENTS as f64;
                        let z1 = length_um * (k + 1) as f64 / SEGMENTS as f64;
                        let r = outer_radius_um + z1 * tan;
                        ([-r, -r, z0], [r, r, z1])
                    })
                    .collect()
            }
            Shape::GaussianBump {
                height_um,
                sigma_um,
            } => {
                let r = 4.0 * sigma_um;
                vec![([-r, -r, 0.0], [r, r, height_um])]
            }
        }
    }
}

/// A 3 x 3 rotation matrix, row-major, mapping local to world coordinates.
pub type Rotation = [[f64; 3]; 3];

/// The identity rotation.
pub const IDENTITY: Rotation = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];

/// Rotation about x by `a` radians.
pub fn rot_x(a: f64) -> Rotation {
    let (s, c) = a.sin_cos();
    [[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]]
}

/// Rotation about y by `a` radians.
pub fn rot_y(a: f64) -> Rotation {
    let (s, c) = a.sin_cos();
    [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]
}

/// Rotation about z by `a` radians.
pub fn rot_z(a: f64) -> Rotation {
    let (s, c) = a.sin_cos();
    [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
}

/// The product `a * b` (apply `b` first).
pub fn mul(a: &Rotation, b: &Rotation) -> Rotation {
    let mut m = [[0.0; 3]; 3];
    for (i, row) in m.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = (0..3).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    m
}

fn apply(r: &Rotation, p: [f64; 3]) -> [f64; 3] {
    [0, 1, 2].map(|i| r[i][0] * p[0] + r[i][1] * p[1] + r[i][2] * p[2])
}

fn apply_transposed(r: &Rotation, p: [f64; 3]) -> [f64; 3] {
    [0, 1, 2].map(|i| r[0][i] * p[0] + r[1][i] * p[1] + r[2][i] * p[2])
}

/// Parameter interval where `lo <= o + t d <= hi` (one coordinate of a line).
fn slab_param(o: f64, d: f64, lo: f64, hi: f64) -> (f64, f64) {
    if d.abs() < 1e-12 {
        if (lo..=hi).contains(&o) {
            (f64::NEG_INFINITY, f64::INFINITY)
        } else {
            (0.0, 0.0)
        }
    } else {
        let (a, b) = ((lo - o) / d, (hi - o) / d);
        (a.min(b), a.max(b))
    }
}

fn intersect(a: (f64, f64), b: (f64, f64)) -> (f64, f64) {
    (a.0.max(b.0), a.1.min(b.1))
}

fn push(out: &mut Vec<(f64, f64)>, iv: (f64, f64)) {
    if iv.1 > iv.0 && iv.0.is_finite() && iv.1.is_finite() {
        out.push(iv);
    }
}

/// Parameter intervals (possibly unbounded) where the line `o + t d` satisfies
/// `x^2 + y^2 <= (r0 + k z)^2`: inside a cylinder (`k = 0`) or a cone about local z.
fn cone_inside(o: [f64; 3], d: [f64; 3], r0: f64, k: f64) -> Vec<(f64, f64)> {
    let rz = r0 + k * o[2];
    let a = d[0] * d[0] + d[1] * d[1] - k * k * d[2] * d[2];
    let b = 2.0 * (o[0] * d[0] + o[1] * d[1] - k * d[2] * rz);
    let c = o[0] * o[0] + o[1] * o[1] - rz * rz;
    const INF: f64 = f64::INFINITY;
    if a.abs() < 1e-12 {
        // Linear: b t + c <= 0.
        if b.abs() < 1e-12 {
            return if c <= 0.0 {
                vec![(-INF, INF)]
            } else {
                Vec::new()
            };
        }
        let t = -c / b;
        return vec![if b > 0.0 { (-INF, t) } else { (t, INF) }];
    }
    let disc = b * b - 4.0 * a * c;
    if disc < 0.0 {
        return if a > 0.0 {
            Vec::new()
        } else {
            vec![(-INF, INF)]
        };
    }
    let r = disc.sqrt();
    let (t1, t2) = {
        let (p, q) = ((-b - r) / (2.0 * a), (-b + r) / (2.0 * a));
        (p.min(q), p.max(q))
    };
    if a > 0.0 {
        vec![(t1, t2)]
    } else {
        vec![(-INF, t1), (t2, INF)]
    }
}

/// Appends `iv` minus the union of `holes` (each already clipped).
fn subtract(iv: (f64, f64), holes: &[(f64, f64)], out: &mut Vec<(f64, f64)>) {
    let mut hs: Vec<(f64, f64)> = holes.to_vec();
    hs.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut start = iv.0;
    for h in hs {
        if h.1 <= start || h.0 >= iv.1 {
            continue;
        }
        push(out, (start, h.0.min(iv.1)));
        start = start.max(h.1);
    }
    push(out, (start, iv.1));
}

/// A shape placed in the body: `world = rotation * local + offset_um`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Part {
    /// The solid.
    pub shape: Shape,
    /// Local-to-world rotation.
    pub rotation: Rotation,
    /// Where the local origin sits, um.
    pub offset_um: [f64; 3],
}

impl Part {
    /// The shape at `offset_um`, unrotated.
    pub fn at(shape: Shape, offset_um: [f64; 3]) -> Self {
        Self {
            shape,
            rotation: IDENTITY,
            offset_um,
        }
    }

    /// The shape rotated by `rotation` about its local origin, then moved to `offset_um`.
    pub fn rotated(shape: Shape, rotation: Rotation, offset_um: [f64; 3]) -> Self {
        Self {
            shape,
            rotation,
            offset_um,
        }
    }

    /// Whether the world point is inside.
    #[cfg(test)]
    pub(crate) fn contains(&self, w: [f64; 3]) -> bool {
        let d = [
            w[0] - self.offset_um[0],
            w[1] - self.offset_um[1],
            w[2] - self.offset_um[2],
        ];
        self.shape.contains(apply_transposed(&self.rotation, d))
    }

    /// Appends to `out` the world-z intervals where the vertical line through world
    /// `(x, y)` is inside the part (exact for every shape but a rotated bump, which is
    /// sampled at 256 points).
    pub(crate) fn chord(&self, x: f64, y: f64, out: &mut Vec<(f64, f64)>) {
        // Line w = (x, y, t): in local coordinates o + t d, and t is world z.
        let o = apply_transposed(
            &self.rotation,
            [
                x - self.offset_um[0],
                y - self.offset_um[1],
                -self.offset_um[2],
            ],
        );
        let d = [
            self.rotation[2][0],
            self.rotation[2][1],
            self.rotation[2][2],
        ];
        self.shape
            .chord(o, d, out, || self.z_range(), |p| self.shape.contains(p));
    }

    /// World bounds `[x_min, x_max, y_min, y_max]` of the part's points with
    /// `z0 <= z <= z1`, conservatively; `None` if there are none.
    pub(crate) fn slab_bounds(&self, z0: f64, z1: f64) -> Option<[f64; 4]> {
        let mut out: Option<[f64; 4]> = None;
        for (lo, hi) in self.shape.local_boxes() {
            let mut b = [
                f64::INFINITY,
                f64::NEG_INFINITY,
                f64::INFINITY,
                f64::NEG_INFINITY,
            ];
            let (mut zmin, mut zmax) = (f64::INFINITY, f64::NEG_INFINITY);
            for corner in 0..8 {
                let c = [
                    if corner & 1 == 0 { lo[0] } else { hi[0] },
                    if corner & 2 == 0 { lo[1] } else { hi[1] },
                    if corner & 4 == 0 { lo[2] } else { hi[2] },
                ];
                let w = apply(&self.rotation, c);
                let w = [
                    w[0] + self.offset_um[0],
                    w[1] + self.offset_um[1],
                    w[2] + self.offset_um[2],
                ];
                b = [
                    b[0].min(w[0]),
                    b[1].max(w[0]),
                    b[2].min(w[1]),
                    b[3].max(w[1]),
                ];
                zmin = zmin.min(w[2]);
                zmax = zmax.max(w[2]);
            }
            if zmax < z0 || zmin > z1 {
                continue;
            }
            out = Some(match out {
                None => b,
                Some(o) => [
                    o[0].min(b[0]),
                    o[1].max(b[1]),
                    o[2].min(b[2]),
                    o[3].max(b[3]),
                ],
            });
        }
        out
    }

    /// World z range `(min, max)` of the part, conservatively.
    pub(crate) fn z_range(&self) -> (f64, f64) {
        let mut r = (f64::INFINITY, f64::NEG_INFINITY);
        for (lo, hi) in self.shape.local_boxes() {
            for corner in 0..8 {
                let c = [
                    if corner & 1 == 0 { lo[0] } else { hi[0] },
                    if corner & 2 == 0 { lo[1] } else { hi[1] },
                    if corner & 4 == 0 { lo[2] } else { hi[2] },
                ];
                let z = apply(&self.rotation, c)[2] + self.offset_um[2];
                r = (r.0.min(z), r.1.max(z));
            }
        }
        r
    }

    fn transformed(&self, r: &Rotation) -> Self {
        Self {
            shape: self.shape,
            rotation: mul(r, &self.rotation),
            offset_um: apply(r, self.offset_um),
        }
    }
}

/// How finely a body is cut into slices for multi-slice propagation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Slicing {
    /// Slice thickness, um. A fraction of the depth of field (the renderer's physics
    /// keeps a part sharp at its own z to within about one slice).
    pub slice_um: f64,
    /// Sub-samples per pixel side over which the slice's transmission is averaged,
    /// 1..=4 (see the renderer's slicing notes).
    pub xy_supersample: usize,
}

impl Slicing {
    pub(crate) fn validate(&self) -> Result<(), CameraError> {
        positive(
            "slicing.slice_um",
            self.slice_um,
            "a finite thickness > 0 um",
        )?;
        if !(1..=4).contains(&self.xy_supersample) {
            return Err(CameraError::InvalidParameter {
                name: "slicing.xy_supersample",
                value: self.xy_supersample as f64,
                expected: "in 1..=4",
            });
        }
        Ok(())
    }
}

/// A transparent object: the union of its parts, of one material, in water. Its local
/// origin is its reference plane: defocus 0 puts the focal plane at local z = 0.
#[derive(Debug, Clone, PartialEq)]
pub struct Body {
    /// What the parts are made of.
    pub material: Material,
    /// The solids; a point is inside the body if it is inside any of them.
    pub parts: Vec<Part>,
    /// How to slice it.
    pub slicing: Slicing,
}

impl Body {
    /// Checks the material, the slicing and every part.
    pub fn validate(&self) -> Result<(), CameraError> {
        self.material.validate("body.material")?;
        self.slicing.validate()?;
        for part in &self.parts {
            part.shape.validate()?;
            for v in part.offset_um {
                in_range("part.offset_um", v, -1e5, 1e5, "finite, within 0.1 m")?;
            }
            if part.rotation.iter().flatten().any(|v| !v.is_finite()) {
                return Err(CameraError::InvalidParameter {
                    name: "part.rotation",
                    value: f64::NAN,
                    expected: "a finite rotation matrix",
                });
            }
        }
        Ok(())
    }

    /// The body rotated rigidly by `r` about its local origin.
    pub fn transformed(&self, r: &Rotation) -> Self {
        Self {
            material: self.material,
            parts: self.parts.iter().map(|p| p.transformed(r)).collect(),
            slicing: self.slicing,
        }
    }

    /// World z range of the body, `None` if it has no parts.
    pub(crate) fn z_range(&self) -> Option<(f64, f64)> {
        self.parts
            .iter()
            .map(Part::z_range)
            .reduce(|a, b| (a.0.min(b.0), a.1.max(b.1)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_tilted_tube_is_hollow_and_tapers() {
        let tube = Shape::Tube {
            length_um: 100.0,
            outer_radius_um: 1.0,
            inner_radius_um: 0.5,
            taper_deg: 5.0,
        };
        // Tilt the axis 30 degrees up from +x.
        let r = rot_y(std::f64::consts::FRAC_PI_2 - 30f64.to_radians());
        let part = Part::rotated(tube, r, [0.0; 3]);
        let axis = apply(&r, [0.0, 0.0, 1.0]);
        assert!((axis[2] - 0.5).abs() < 1e-12 && axis[0] > 0.8);
        let on_axis = axis.map(|v| v * 50.0);
        assert!(!part.contains(on_axis), "the bore is open");
        let r_out = 1.0 + 50.0 * 5f64.to_radians().tan();
        let wall = [on_axis[0], on_axis[1] + 0.8 * r_out, on_axis[2]];
        assert!(part.contains(wall));
        let b = part.slab_bounds(20.0, 30.0).unwrap();
        assert!(b[0] > 20.0 && b[1] < 70.0, "{b:?}");
        assert!(part.slab_bounds(60.0, 70.0).is_none());
    }

    #[test]
    fn rotations_compose_as_documented() {
        let m = mul(
            &rot_z(std::f64::consts::FRAC_PI_2),
            &rot_x(std::f64::consts::FRAC_PI_2),
        );
        // x stays x under rot_x, then rot_z takes x to y.
        let v = apply(&m, [1.0, 0.0, 0.0]);
        assert!((v[1] - 1.0).abs() < 1e-12);
    }

    #[test]
    fn bad_shapes_are_rejected_by_name() {
        let body = Body {
            material: Material::IP_L_780,
            parts: vec![Part::at(
                Shape::Tube {
                    length_um: 1.0,
                    outer_radius_um: 1.0,
                    inner_radius_um: 2.0,
                    taper_deg: 0.0,
                },
                [0.0; 3],
            )],
            slicing: Slicing {
                slice_um: 0.25,
                xy_supersample: 2,
            },
        };
        let e = body.validate().unwrap_err();
        assert!(
            e.to_string().contains("shape.tube.inner_radius_um = 2"),
            "{e}"
        );
    }
}
