//! Cutting a body into thin slabs and each slab into a phase-and-amplitude screen.
//!
//! Owns the projection approximation within one slab; knows nothing about propagation
//! or the camera. Multi-slice propagation (Cowley & Moodie, *Acta Cryst.* 10, 609
//! (1957); in optics the "beam propagation method", e.g. Kamilov et al., *Optica* 2,
//! 517 (2015)) replaces the object by phase screens `dz` apart, at `z = k dz` from the
//! body's reference plane; screen `k` multiplies the field by
//! `t(x, y) = exp(i k0 (n - n_m) L_k(x, y) - k0 kappa L_k(x, y))`, where `L_k` is the
//! path through the material weighted by the hat `max(0, 1 - |z - k dz| / dz)`: the
//! material between two screens is shared between them linearly (the weights of all
//! screens sum to 1, so the screens add up to the projected path). Hard slab edges
//! instead would cut a tilted wall into strips whose phase jumps at every slab boundary
//! and print the slab spacing into the image; the hat keeps each screen's phase smooth.
//! A thin object at the reference plane lies on screen 0 and is in focus at defocus 0.
//!
//! `L` is found exactly (the chords of vertical lines through the shapes) at
//! `xy_supersample^2` sub-pixels and averaged per pixel, so each slab's screen has a
//! smooth phase and slabs cut through a tilted wall add up to the wall's projected
//! phase. What the averaging would lose is light that structure finer than a pixel
//! deflects: on a grid that holds every propagating wave (Nyquist
//! `1 / (2 dx) >= n_m / lambda`, the 100x case) nothing is lost, since the deflected
//! waves are on the grid, and a pure phase object stays pure phase (`|t| = 1`, so it is
//! exactly invisible in focus). On a coarser grid (the 4x case, 1.6 um pixels against a
//! pipette wall of a few um) the light that the whole body's projected phase deflects
//! beyond the grid's band, and so far beyond the objective's NA, is lost as from a real
//! objective: the pixel keeps the modulus `A = |mean over sub-pixels of
//! exp(i k0 (n - n_m) L_total)|` of the box-filtered projected transmission, spread over
//! the slabs in proportion to their path (`A^(L_slab / L_total)` each), instead of
//! aliasing back into the band.

use rustfft::num_complex::Complex32;

use super::error::CameraError;
use super::geometry::Body;
use super::propagation::Grid;

/// Most slabs a body may span.
pub(crate) const MAX_SLABS: usize = 4096;

/// A sparse transmission screen: `field[indices[i]] *= values[i]`, 1 elsewhere.
#[derive(Debug, Default)]
pub(crate) struct Screen {
    pub(crate) indices: Vec<u32>,
    pub(crate) values: Vec<Complex32>,
}

impl Screen {
    /// Multiplies a row-major field by the screen.
    pub(crate) fn apply(&self, field: &mut [Complex32]) {
        for (&i, &t) in self.indices.iter().zip(&self.values) {
            field[i as usize] *= t;
        }
    }
}

/// Most sub-sample columns a body's footprint may hold (memory for the chord cache).
const MAX_COLUMNS: usize = 1 << 26;

/// Computes the screens of one body on one grid.
///
/// The chords of every sub-sample's vertical line through the body (world-z intervals
/// inside the material, exact for every shape) are found once, so each slab only clips
/// them: the path length is exact, with no quantisation in z.
pub(crate) struct Slicer<'a> {
    body: &'a Body,
    grid: &'a Grid,
    /// `(-k0 kappa, k0 (n - n_m))`: log-amplitude and phase per um of material.
    per_um: (f64, f64),
    /// Inclusive pixel rectangle `[j0, j1, i0, i1]` of the body's footprint.
    footprint: Option<[usize; 4]>,
    /// Per footprint pixel and sub-sample, where its chords start in `chords`.
    starts: Vec<u32>,
    /// Merged world-z intervals inside the material.
    chords: Vec<(f64, f64)>,
    /// Per footprint pixel, `ln(A) / mean L_total` (<= 0): the sub-pixel deflection loss
    /// per um of path (0 on a fine grid).
    loss_per_um: Vec<f64>,
    /// Path length in the material per sub-sample of the current slab, um.
    path: Vec<f64>,
}

impl<'a> Slicer<'a> {
    pub(crate) fn new(body: &'a Body, grid: &'a Grid) -> Result<Self, CameraError> {
        let dn = body.material.index - grid.medium_index;
        let ss = body.slicing.xy_supersample;
        let mut slicer = Self {
            body,
            grid,
            per_um: (-grid.k0 * body.material.extinction, grid.k0 * dn),
            footprint: None,
            starts: vec![0],
            chords: Vec::new(),
            loss_per_um: Vec::new(),
            path: Vec::new(),
        };
        let rects: Vec<(usize, [i64; 4])> = body
            .parts
            .iter()
            .enumerate()
            .filter_map(|(n, p)| {
                p.slab_bounds(f64::NEG_INFINITY, f64::INFINITY)
                    .and_then(|b| slicer.pixel_rect(b))
                    .map(|r| (n, r))
            })
            .collect();
        let Some(u) = union_rect(&rects) else {
            return Ok(slicer);
        };
        let (uw, uh) = ((u[1] - u[0] + 1) as usize, (u[3] - u[2] + 1) as usize);
        if uw * uh * ss * ss > MAX_COLUMNS {
            return Err(CameraError::InvalidParameter {
                name: "slicing.xy_supersample",
                value: ss as f64,
                expected: "small enough that footprint pixels x supersample^2 <= 2^26",
            });
        }
        let offs = sub_offsets(ss, grid.dx_um);
        let coarse = 0.5 / grid.dx_um < grid.n_over_lambda;
        let mut scratch = Vec::new();
        slicer.starts.reserve(uw * uh * ss * ss);
        slicer.loss_per_um.reserve(uw * uh);
        for i in u[2]..=u[3] {
            let y = grid.y_um(i as usize);
            for j in u[0]..=u[1] {
                let x = grid.x_um(j as usize);
                let (mut l_sum, mut re, mut im) = (0.0, 0.0, 0.0);
                for oy in &offs {
                    for ox in &offs {
                        scratch.clear();
                        for (n, r) in &rects {
                            if (r[0]..=r[1]).contains(&j) && (r[2]..=r[3]).contains(&i) {
                                body.parts[*n].chord(x + ox, y + oy, &mut scratch);
                            }
                        }
                        let first = slicer.chords.len();
                        merge_into(&mut scratch, &mut slicer.chords);
                        let l: f64 = slicer.chords[first..].iter().map(|c| c.1 - c.0).sum();
                        let (sn, cs) = (slicer.per_um.1 * l).sin_cos();
                        l_sum += l;
                        re += cs;
                        im += sn;
                        slicer.starts.push(slicer.chords.len() as u32);
                    }
                }
                let subs = (ss * ss) as f64;
                let l_mean = l_sum / subs;
                let a = (re * re + im * im).sqrt() / subs;
                slicer
                    .loss_per_um
                    .push(if coarse && l_mean > 0.0 && a > 0.0 {
                        (a.ln() / l_mean).min(0.0)
                    } else if coarse && l_mean > 0.0 {
                        -1e3 // the sub-pixel phases cancel exactly: no light stays in band
                    } else {
                        0.0
                    });
            }
        }
        slicer.footprint = Some(u.map(|v| v as usize));
        Ok(slicer)
    }

    /// The inclusive pixel rectangle `[j0, j1, i0, i1]` overlapping world bounds `b`
    /// (`[x_min, x_max, y_min, y_max]`), clipped to the grid.
    fn pixel_rect(&self, b: [f64; 4]) -> Option<[i64; 4]> {
        let g = self.grid;
        let col = |x: f64| x / g.dx_um + (g.width / 2) as f64;
        let row = |y: f64| y / g.dx_um + (g.height / 2) as f64;
        let clamp = |v: f64, n: usize| v.clamp(-1.0, n as f64) as i64;
        let j0 = clamp((col(b[0]) - 0.5).floor(), g.width).max(0);
        let j1 = clamp((col(b[1]) + 0.5).ceil(), g.width).min(g.width as i64 - 1);
        let i0 = clamp((row(b[2]) - 0.5).floor(), g.height).max(0);
        let i1 = clamp((row(b[3]) + 0.5).ceil(), g.height).min(g.height as i64 - 1);
        (j0 <= j1 && i0 <= i1).then_some([j0, j1, i0, i1])
    }

    /// Slab indices the body can touch, top (far from the objective, where the light
    /// enters) first: `(k_top, k_bottom)`, or `None` for an empty body.
    pub(crate) fn slab_range(
        &self,
        scene: &'static str,
    ) -> Result<Option<(i64, i64)>, CameraError> {
        if self.footprint.is_none() {
            return Ok(None);
        }
        let Some((z_min, z_max)) = self.body.z_range() else {
            return Ok(None);
        };
        let dz = self.body.slicing.slice_um;
        let top = (z_max / dz).ceil() as i64;
        let bottom = (z_min / dz).floor() as i64;
        let slabs = (top - bottom + 1).max(0) as usize;
        if slabs > MAX_SLABS {
            return Err(CameraError::TooManySlices {
                scene,
                depth_um: z_max - z_min,
                slice_um: dz,
                slices: slabs,
                max: MAX_SLABS,
            });
        }
        Ok(Some((top, bottom)))
    }

    /// Fills `out` with slab `k`'s screen; returns whether it has any material.
    pub(crate) fn screen(&mut self, k: i64, out: &mut Screen) -> bool {
        out.indices.clear();
        out.values.clear();
        let Some(fp) = self.footprint else {
            return false;
        };
        let dz = self.body.slicing.slice_um;
        let zk = k as f64 * dz;
        let (z0, z1) = (zk - dz, zk + dz);
        let rects: Vec<(usize, [i64; 4])> = self
            .body
            .parts
            .iter()
            .enumerate()
            .filter_map(|(n, p)| {
                p.slab_bounds(z0, z1)
                    .and_then(|b| self.pixel_rect(b))
                    .map(|r| (n, r))
            })
            .collect();
        let Some(u) = union_rect(&rects) else {
            return false;
        };
        let ss = self.body.slicing.xy_supersample;
        let subs = ss * ss;
        let fw = fp[1] - fp[0] + 1;
        let (la, ph) = self.per_um;
        let inv = 1.0 / subs as f64;
        self.path.resize(subs, 0.0);
        for i in u[2] as usize..=u[3] as usize {
            for j in u[0] as usize..=u[1] as usize {
                // Every part rectangle lies inside the footprint.
                let base = ((i - fp[2]) * fw + (j - fp[0])) * subs;
                let mut any = false;
                for (c, p) in self.path.iter_mut().enumerate() {
                    let (a, b) = (
                        self.starts[base + c] as usize,
                        self.starts[base + c + 1] as usize,
                    );
                    *p = self.chords[a..b]
                        .iter()
                        .map(|&(lo, hi)| {
                            dz * (hat_integral((hi - zk) / dz) - hat_integral((lo - zk) / dz))
                        })
                        .sum();
                    any |= *p > 0.0;
                }
                if !any {
                    continue;
                }
                let mean = self.path.iter().sum::<f64>() * inv;
                let loss = self.loss_per_um[(i - fp[2]) * fw + (j - fp[0])];
                let t = cis((la + loss) * mean, ph * mean);
                out.indices.push((i * self.grid.width + j) as u32);
                out.values.push(t);
            }
        }
        !out.indices.is_empty()
    }
}

fn union_rect(rects: &[(usize, [i64; 4])]) -> Option<[i64; 4]> {
    rects.iter().map(|r| r.1).reduce(|a, r| {
        [
            a[0].min(r[0]),
            a[1].max(r[1]),
            a[2].min(r[2]),
            a[3].max(r[3]),
        ]
    })
}

/// Sub-sample offsets across one pixel of side `dx`.
fn sub_offsets(ss: usize, dx: f64) -> Vec<f64> {
    (0..ss)
        .map(|a| ((a as f64 + 0.5) / ss as f64 - 0.5) * dx)
        .collect()
}

/// Sorts `iv` and appends its union, as disjoint intervals, to `out`.
fn merge_into(iv: &mut [(f64, f64)], out: &mut Vec<(f64, f64)>) {
    iv.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut cur: Option<(f64, f64)> = None;
    for &(lo, hi) in iv.iter() {
        cur = match cur {
            Some((a, b)) if lo <= b => Some((a, b.max(hi))),
            Some(done) => {
                out.push(done);
                Some((lo, hi))
            }
            None => Some((lo, hi)),
        };
    }
    out.extend(cur);
}

/// `integral from -inf to u of max(0, 1 - |v|) dv`.
fn hat_integral(u: f64) -> f64 {
    if u <= -1.0 {
        0.0
    } else if u <= 0.0 {
        0.5 * (u + 1.0) * (u + 1.0)
    } else if u < 1.0 {
        1.0 - 0.5 * (1.0 - u) * (1.0 - u)
    } else {
        1.0
    }
}

/// `exp(log_amp + i phase)`.
fn cis(log_amp: f64, phase: f64) -> Complex32 {
    let a = log_amp.exp();
    let (s, c) = phase.sin_cos();
    Complex32::new((a * c) as f32, (a * s) as f32)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::geometry::{rot_x, Material, Part, Shape, Slicing};

    fn grid() -> Grid {
        Grid {
            width: 32,
            height: 32,
            dx_um: 0.1,
            n_over_lambda: 1.33 / 0.55,
            k0: 2.0 * std::f64::consts::PI / 0.55,
            medium_index: 1.33,
        }
    }

    #[test]
    fn a_slab_through_a_cuboid_has_its_phase() {
        let body = Body {
            material: Material {
                index: 1.52,
                extinction: 0.0,
            },
            parts: vec![Part::at(
                Shape::Cuboid {
                    size_um: [1.0, 1.0, 2.0],
                },
                [0.0; 3],
            )],
            slicing: Slicing {
                slice_um: 0.25,
                xy_supersample: 2,
            },
        };
        let g = grid();
        let mut slicer = Slicer::new(&body, &g).unwrap();
        assert_eq!(slicer.slab_range("test").unwrap(), Some((4, -4)));
        let mut screen = Screen::default();
        assert!(slicer.screen(0, &mut screen));
        // Centre pixel: the whole slab is material.
        let centre = 16 * 32 + 16;
        let at = screen.indices.iter().position(|&i| i == centre).unwrap();
        let want = g.k0 * (1.52 - 1.33) * 0.25;
        let got = screen.values[at].arg() as f64;
        assert!((got - want).abs() < 1e-5, "{got} vs {want}");
        assert!((screen.values[at].norm() - 1.0).abs() < 1e-6);
        // Outside the box (x = +0.8 um) the screen is 1 (not listed).
        assert!(!screen.indices.contains(&(16 * 32 + 24)));
        assert!(!slicer.screen(9, &mut screen));
    }

    #[test]
    fn overlapping_parts_count_once_and_rotated_parts_are_sampled() {
        let slicing = Slicing {
            slice_um: 1.0,
            xy_supersample: 1,
        };
        let cube = Shape::Cuboid {
            size_um: [1.0, 1.0, 1.0],
        };
        let body = Body {
            material: Material {
                index: 1.43,
                extinction: 0.0,
            },
            parts: vec![Part::at(cube, [0.0; 3]), Part::at(cube, [0.0, 0.0, 0.25])],
            slicing,
        };
        let g = grid();
        let mut screen = Screen::default();
        assert!(Slicer::new(&body, &g).unwrap().screen(0, &mut screen));
        let centre = 16 * 32 + 16;
        let at = screen.indices.iter().position(|&i| i == centre).unwrap();
        // Union [-0.5, 0.75] (not 1.75 um of path), weighted by screen 0's hat over
        // [-1, 1]: F(0.75) - F(-0.5) = 0.96875 - 0.125.
        let want = g.k0 * 0.1 * 0.84375;
        assert!((screen.values[at].arg() as f64 - want).abs() < 1e-5);
        // The same cube turned by 45 degrees about x: the vertical chord through the
        // centre is [-1/sqrt(2), 1/sqrt(2)], weighted 1 - (1 - 1/sqrt(2))^2.
        let turned = Body {
            parts: vec![Part::rotated(
                cube,
                rot_x(std::f64::consts::FRAC_PI_4),
                [0.0; 3],
            )],
            ..body
        };
        assert!(Slicer::new(&turned, &g).unwrap().screen(0, &mut screen));
        let at = screen.indices.iter().position(|&i| i == centre).unwrap();
        let want = g.k0 * 0.1 * (1.0 - (1.0 - 0.5f64.sqrt()).powi(2));
        assert!((screen.values[at].arg() as f64 - want).abs() < 1e-5);
    }

    #[test]
    fn the_hats_share_a_layer_between_neighbouring_screens() {
        // A layer from 0.25 to 0.75 um between screens 0 and 1 (dz = 1): halves.
        let a = hat_integral(0.75) - hat_integral(0.25);
        let b = hat_integral(0.75 - 1.0) - hat_integral(0.25 - 1.0);
        assert!((a - 0.25).abs() < 1e-12 && (b - 0.25).abs() < 1e-12);
    }

    #[test]
    fn merging_unites_overlaps() {
        let mut iv = vec![(2.0, 3.0), (0.0, 1.0), (0.5, 1.5)];
        let mut out = Vec::new();
        merge_into(&mut iv, &mut out);
        assert_eq!(out, vec![(0.0, 1.5), (2.0, 3.0)]);
    }
}
