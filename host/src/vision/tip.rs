//! Where a micropipette's tip is in the image (issue 7, pipette servoing): the pipette
//! is a dark, thin, tapered shape entering the field from one edge, and its tip is the
//! end of that shape away from the edge.
//!
//! Steps, all on the pixels of one frame:
//! 1. A 5 x 5 box mean (integral image), which lowers the sensor noise five-fold.
//! 2. The background: a quadratic surface in x and y (the illumination's vignetting),
//!    fitted by least squares to a grid of samples, then fitted again without the
//!    samples darker than 3 robust sigmas (the pipette).
//! 3. Dark pixels: more than [`TipConfig::threshold_sigma`] robust sigmas below the
//!    background. The largest 8-connected set of them is the pipette.
//! 4. Its principal axis (second moments); of its two ends along that axis, the one
//!    touching the frame's border is the body, the other the tip. The tip is the mean
//!    position of the pipette's pixels within [`TipConfig::tip_band_px`] of that end.
//!
//! The tip found this way is the end of the *visible* dark shape: far from focus the
//! last micrometres of a 1 um tip fade into the background, so the point moves a few
//! tens of micrometres along the axis with defocus. A region of interest centred there
//! still holds the tip's taper, which is what the fine search needs.
//!
//! This module owns only the image analysis; what to do with the tip is the servo's.

use super::image::{GrayImage, Roi};

/// How the tip is looked for.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TipConfig {
    /// How many robust sigmas (of the box-filtered background) a pixel must lie below
    /// the background to count as pipette.
    pub threshold_sigma: f64,
    /// Fewest pixels the pipette must cover.
    pub min_pixels: usize,
    /// A shape within this many pixels of the border touches it.
    pub border_px: usize,
    /// Pixels within this distance of the far end along the axis make up the tip.
    pub tip_band_px: f64,
}

impl Default for TipConfig {
    fn default() -> Self {
        TipConfig {
            threshold_sigma: 4.0,
            min_pixels: 150,
            border_px: 3,
            tip_band_px: 4.0,
        }
    }
}

/// A tip found in a frame.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Tip {
    /// Column of the tip, pixels (pixel centres at integers).
    pub x_px: f64,
    /// Row of the tip, pixels.
    pub y_px: f64,
    /// Unit vector along the pipette from the tip towards the body, image axes.
    pub axis: [f64; 2],
    /// Pixels in the pipette's shape.
    pub pixels: usize,
    /// Mean darkness of the shape below the background, in robust sigmas.
    pub contrast_sigma: f64,
}

/// Why no tip was found.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TipError {
    /// No dark shape large enough.
    #[error(
        "no pipette in the frame: the largest dark shape covers {pixels} pixels \
         (at least {min_pixels} needed)"
    )]
    NotFound {
        /// Pixels of the largest dark shape.
        pixels: usize,
        /// The minimum.
        min_pixels: usize,
    },
    /// The tip is at the frame's edge or beyond it.
    #[error(
        "the pipette's tip has left the frame: both ends of the pipette touch the border \
         (or the tip is within {border_px} px of it, at {x_px:.0},{y_px:.0})"
    )]
    LeftFrame {
        /// Where the shape's far end is, pixels.
        x_px: f64,
        /// Row.
        y_px: f64,
        /// The border width.
        border_px: usize,
    },
    /// The image is too small to analyse.
    #[error("a {width}x{height} image is too small to look for a pipette tip (32x32 at least)")]
    TooSmall {
        /// Width, px.
        width: usize,
        /// Height, px.
        height: usize,
    },
}

/// Box radius of the first step, pixels.
const BOX_R: usize = 2;
/// Background samples are taken every this many pixels.
const GRID: usize = 8;

/// Finds the tip of the pipette in `img`.
pub fn locate_tip(img: &GrayImage, cfg: &TipConfig) -> Result<Tip, TipError> {
    let (w, h) = (img.width(), img.height());
    if w < 32 || h < 32 {
        return Err(TipError::TooSmall {
            width: w,
            height: h,
        });
    }
    let smooth = box_mean(&img.to_f32(), w, h, BOX_R);
    let (bg, sigma) = background(&smooth, w, h);
    let limit = cfg.threshold_sigma * sigma;
    let dark: Vec<bool> = (0..w * h)
        .map(|i| {
            let (x, y) = (i % w, i / w);
            bg.at(x, y) - f64::from(smooth[i]) > limit
        })
        .collect();
    let shape = largest_component(&dark, w, h);
    if shape.len() < cfg.min_pixels {
        return Err(TipError::NotFound {
            pixels: shape.len(),
            min_pixels: cfg.min_pixels,
        });
    }
    let n = shape.len() as f64;
    let (mut mx, mut my) = (0.0, 0.0);
    for &i in &shape {
        mx += (i % w) as f64;
        my += (i / w) as f64;
    }
    mx /= n;
    my /= n;
    let (mut sxx, mut sxy, mut syy, mut depth) = (0.0, 0.0, 0.0, 0.0);
    for &i in &shape {
        let (dx, dy) = ((i % w) as f64 - mx, (i / w) as f64 - my);
        sxx += dx * dx;
        sxy += dx * dy;
        syy += dy * dy;
        depth += bg.at(i % w, i / w) - f64::from(smooth[i]);
    }
    // Major axis of the second-moment ellipse.
    let theta = 0.5 * (2.0 * sxy).atan2(sxx - syy);
    let u = [theta.cos(), theta.sin()];
    let t = |i: usize| ((i % w) as f64 - mx) * u[0] + ((i / w) as f64 - my) * u[1];
    let (mut t_min, mut t_max) = (f64::INFINITY, f64::NEG_INFINITY);
    for &i in &shape {
        let v = t(i);
        t_min = t_min.min(v);
        t_max = t_max.max(v);
    }
    let b = cfg.border_px;
    let on_border = |i: usize| {
        let (x, y) = (i % w, i / w);
        x < b || y < b || x + b >= w || y + b >= h
    };
    // Which ends touch the border: look at the pixels within the tip band of each end.
    let band = cfg.tip_band_px.max(1.0);
    let low_touches = shape.iter().any(|&i| t(i) <= t_min + band && on_border(i));
    let high_touches = shape.iter().any(|&i| t(i) >= t_max - band && on_border(i));
    let (tip_low, sign) = match (low_touches, high_touches) {
        (false, true) => (true, 1.0),
        (true, false) => (false, -1.0),
        // Neither: the wider end is the body. Both: the tip is off the frame.
        (false, false) => {
            let near = |lo: bool| {
                shape
                    .iter()
                    .filter(|&&i| {
                        if lo {
                            t(i) <= t_min + 4.0 * band
                        } else {
                            t(i) >= t_max - 4.0 * band
                        }
                    })
                    .count()
            };
            if near(true) <= near(false) {
                (true, 1.0)
            } else {
                (false, -1.0)
            }
        }
        (true, true) => {
            return Err(TipError::LeftFrame {
                x_px: mx + u[0] * t_min,
                y_px: my + u[1] * t_min,
                border_px: b,
            })
        }
    };
    let (mut tx, mut ty, mut k) = (0.0, 0.0, 0usize);
    for &i in &shape {
        let v = t(i);
        let inside = if tip_low {
            v <= t_min + band
        } else {
            v >= t_max - band
        };
        if inside {
            tx += (i % w) as f64;
            ty += (i / w) as f64;
            k += 1;
        }
    }
    let (tx, ty) = (tx / k.max(1) as f64, ty / k.max(1) as f64);
    let margin = b as f64;
    if tx < margin || ty < margin || tx > (w - 1) as f64 - margin || ty > (h - 1) as f64 - margin {
        return Err(TipError::LeftFrame {
            x_px: tx,
            y_px: ty,
            border_px: b,
        });
    }
    Ok(Tip {
        x_px: tx,
        y_px: ty,
        axis: [sign * u[0], sign * u[1]],
        pixels: shape.len(),
        contrast_sigma: depth / n / sigma,
    })
}

impl Tip {
    /// A `size x size` region centred on the point `offset_px` from the tip along the
    /// pipette (0: on the tip), moved inside a `width x height` frame; `None` if the
    /// frame is smaller than the region.
    pub fn roi(&self, size: usize, offset_px: f64, width: usize, height: usize) -> Option<Roi> {
        Roi::centred_clamped(
            self.x_px + offset_px * self.axis[0],
            self.y_px + offset_px * self.axis[1],
            size,
            size,
            width,
            height,
        )
    }
}

/// Mean over a `(2r+1)^2` box (shrunk at the borders), by an integral image.
fn box_mean(p: &[f32], w: usize, h: usize, r: usize) -> Vec<f32> {
    let mut s = vec![0f64; (w + 1) * (h + 1)];
    for y in 0..h {
        let mut row = 0f64;
        for x in 0..w {
            row += f64::from(p[y * w + x]);
            s[(y + 1) * (w + 1) + x + 1] = s[y * (w + 1) + x + 1] + row;
        }
    }
    let mut out = vec![0f32; w * h];
    for y in 0..h {
        let (y0, y1) = (y.saturating_sub(r), (y + r + 1).min(h));
        for x in 0..w {
            let (x0, x1) = (x.saturating_sub(r), (x + r + 1).min(w));
            let sum = s[y1 * (w + 1) + x1] - s[y0 * (w + 1) + x1] - s[y1 * (w + 1) + x0]
                + s[y0 * (w + 1) + x0];
            out[y * w + x] = (sum / ((x1 - x0) * (y1 - y0)) as f64) as f32;
        }
    }
    out
}

/// A quadratic surface `c0 + c1 x + c2 y + c3 x^2 + c4 xy + c5 y^2` over coordinates
/// scaled to -1..1.
#[derive(Debug, Clone, Copy)]
struct Surface {
    c: [f64; 6],
    sx: f64,
    sy: f64,
}

impl Surface {
    fn terms(&self, x: usize, y: usize) -> [f64; 6] {
        let u = x as f64 * self.sx - 1.0;
        let v = y as f64 * self.sy - 1.0;
        [1.0, u, v, u * u, u * v, v * v]
    }
    fn at(&self, x: usize, y: usize) -> f64 {
        let t = self.terms(x, y);
        (0..6).map(|k| self.c[k] * t[k]).sum()
    }
}

/// The background surface and the robust sigma of the residuals about it.
fn background(p: &[f32], w: usize, h: usize) -> (Surface, f64) {
    let mut s = Surface {
        c: [0.0; 6],
        sx: 2.0 / (w - 1) as f64,
        sy: 2.0 / (h - 1) as f64,
    };
    let samples: Vec<(usize, usize)> = (GRID / 2..h)
        .step_by(GRID)
        .flat_map(|y| (GRID / 2..w).step_by(GRID).map(move |x| (x, y)))
        .collect();
    let mut keep = vec![true; samples.len()];
    let mut sigma = f64::INFINITY;
    for _pass in 0..2 {
        fit(&mut s, p, w, &samples, &keep);
        let r: Vec<f64> = samples
            .iter()
            .map(|&(x, y)| f64::from(p[y * w + x]) - s.at(x, y))
            .collect();
        sigma = robust_sigma(&r);
        for (k, &ri) in keep.iter_mut().zip(&r) {
            *k = ri > -3.0 * sigma;
        }
    }
    (s, sigma.max(1e-6))
}

/// Least squares over the kept samples (normal equations, solved by Gaussian
/// elimination; a flat surface when they are singular).
fn fit(s: &mut Surface, p: &[f32], w: usize, samples: &[(usize, usize)], keep: &[bool]) {
    let mut m = [[0f64; 7]; 6];
    let mut mean = (0.0, 0usize);
    for (&(x, y), _) in samples.iter().zip(keep).filter(|(_, &k)| k) {
        let t = s.terms(x, y);
        let v = f64::from(p[y * w + x]);
        for r in 0..6 {
            for c in 0..6 {
                m[r][c] += t[r] * t[c];
            }
            m[r][6] += t[r] * v;
        }
        mean.0 += v;
        mean.1 += 1;
    }
    s.c = solve6(m).unwrap_or([mean.0 / mean.1.max(1) as f64, 0.0, 0.0, 0.0, 0.0, 0.0]);
}

/// Solves the 6 x 6 system in the augmented matrix `m` by elimination with partial
/// pivoting; `None` if it is (numerically) singular.
fn solve6(mut m: [[f64; 7]; 6]) -> Option<[f64; 6]> {
    let scale = m
        .iter()
        .map(|r| r[..6].iter().fold(0f64, |a, v| a.max(v.abs())))
        .fold(0f64, f64::max);
    for col in 0..6 {
        let piv = (col..6).max_by(|&a, &b| m[a][col].abs().total_cmp(&m[b][col].abs()))?;
        if m[piv][col].abs() <= 1e-12 * scale.max(1e-300) {
            return None;
        }
        m.swap(col, piv);
        let pivot = m[col];
        for (r, row) in m.iter_mut().enumerate() {
            if r != col {
                let f = row[col] / pivot[col];
                for (v, p) in row[col..].iter_mut().zip(&pivot[col..]) {
                    *v -= f * p;
                }
            }
        }
    }
    let mut x = [0f64; 6];
    for (k, xi) in x.iter_mut().enumerate() {
        *xi = m[k][6] / m[k][k];
    }
    x.iter().all(|v| v.is_finite()).then_some(x)
}

/// 1.4826 times the median absolute deviation from the median.
fn robust_sigma(r: &[f64]) -> f64 {
    let med = median(r.to_vec());
    median(r.iter().map(|v| (v - med).abs()).collect()) * 1.4826
}

fn median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Indices of the largest 8-connected set of `true` pixels.
fn largest_component(mask: &[bool], w: usize, h: usize) -> Vec<usize> {
    let mut seen = vec![false; mask.len()];
    let mut best: Vec<usize> = Vec::new();
    let mut stack = Vec::new();
    for start in 0..mask.len() {
        if !mask[start] || seen[start] {
            continue;
        }
        let mut comp = Vec::new();
        seen[start] = true;
        stack.push(start);
        while let Some(i) = stack.pop() {
            comp.push(i);
            let (x, y) = (i % w, i / w);
            for dy in -1i64..=1 {
                for dx in -1i64..=1 {
                    let (nx, ny) = (x as i64 + dx, y as i64 + dy);
                    if nx < 0 || ny < 0 || nx >= w as i64 || ny >= h as i64 {
                        continue;
                    }
                    let j = ny as usize * w + nx as usize;
                    if mask[j] && !seen[j] {
                        seen[j] = true;
                        stack.push(j);
                    }
                }
            }
        }
        if comp.len() > best.len() {
            best = comp;
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A synthetic frame: vignetted background, a dark wedge from (x0, cy) to the right
    /// edge, widening to `w_end` px, plus seeded noise.
    fn wedge(w: usize, h: usize, x0: f64, cy: f64, w_end: f64, noise: f64) -> Vec<u8> {
        let mut state = 0x1234_5678_u64;
        let mut out = vec![0u8; w * h];
        for y in 0..h {
            for x in 0..w {
                let (u, v) = (x as f64 / w as f64 - 0.5, y as f64 / h as f64 - 0.5);
                let mut val = 150.0 * (1.0 - 0.3 * (u * u + v * v));
                let xf = x as f64;
                if xf >= x0 {
                    let half = 0.5 + 0.5 * w_end * (xf - x0) / (w as f64 - x0);
                    if (y as f64 - cy).abs() <= half {
                        val -= 50.0;
                    }
                }
                state = state
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                let r = ((state >> 33) as f64 / (1u64 << 31) as f64) - 0.5;
                out[y * w + x] = (val + noise * r * 3.46).clamp(0.0, 255.0) as u8;
            }
        }
        out
    }

    #[test]
    fn finds_the_tip_of_a_wedge_within_two_pixels() {
        let (w, h) = (200, 160);
        let px = wedge(w, h, 60.0, 80.0, 20.0, 3.0);
        let img = GrayImage::new_u8(w, h, &px).unwrap();
        let tip = locate_tip(&img, &TipConfig::default()).unwrap();
        assert!((tip.x_px - 60.0).abs() <= 2.5, "{tip:?}");
        assert!((tip.y_px - 80.0).abs() <= 1.5, "{tip:?}");
        // The body is towards +x.
        assert!(tip.axis[0] > 0.99, "{tip:?}");
        assert!(tip.contrast_sigma > 4.0);
    }

    #[test]
    fn a_pipette_crossing_the_whole_frame_has_left_it() {
        let (w, h) = (200, 160);
        let px = wedge(w, h, -10.0, 80.0, 20.0, 3.0);
        let img = GrayImage::new_u8(w, h, &px).unwrap();
        assert!(matches!(
            locate_tip(&img, &TipConfig::default()),
            Err(TipError::LeftFrame { .. })
        ));
    }

    #[test]
    fn an_empty_frame_has_no_pipette() {
        let (w, h) = (200, 160);
        let px = wedge(w, h, 500.0, 80.0, 20.0, 3.0);
        let img = GrayImage::new_u8(w, h, &px).unwrap();
        assert!(matches!(
            locate_tip(&img, &TipConfig::default()),
            Err(TipError::NotFound { .. })
        ));
        let small = [0u8; 16 * 16];
        let img = GrayImage::new_u8(16, 16, &small).unwrap();
        assert!(matches!(
            locate_tip(&img, &TipConfig::default()),
            Err(TipError::TooSmall { .. })
        ));
    }
}
