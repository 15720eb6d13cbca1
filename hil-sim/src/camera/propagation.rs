//! Scalar angular-spectrum propagation in a homogeneous medium.
//!
//! Owns the sample-plane grid (sampling, spatial frequencies) and the free-space
//! transfer function; knows nothing about objects, pupils or sensors.
//!
//! A monochromatic scalar field `u(x, y, z)` in a medium of index `n` is a sum of plane
//! waves `U(fx, fy) exp(i 2 pi (fx x + fy y))`; propagating it by `dz` (along the light)
//! multiplies each by the exact transfer function
//! `H(fx, fy; dz) = exp(i 2 pi dz sqrt((n / lambda)^2 - fx^2 - fy^2))`
//! for propagating waves, and evanescent waves (`fx^2 + fy^2 > (n / lambda)^2`) are
//! dropped (Goodman, *Introduction to Fourier Optics*, 3rd ed., section 3.10;
//! time dependence `exp(-i omega t)`, so a phase delay is `+i`). The constant
//! `exp(i 2 pi dz n / lambda)` common to all frequencies is left out: it changes no
//! intensity and keeps the phases small enough for `f32`.

use rustfft::num_complex::Complex32;

use super::fft2::Fft2;

/// The sample-plane grid: `width` x `height` samples `dx_um` apart, centred on the
/// optical axis, in a medium of index `medium_index` at `wavelength_um`.
#[derive(Debug, Clone)]
pub(crate) struct Grid {
    pub(crate) width: usize,
    pub(crate) height: usize,
    pub(crate) dx_um: f64,
    /// `n_medium / lambda`, cycles per um.
    pub(crate) n_over_lambda: f64,
    /// Vacuum wavenumber `2 pi / lambda`, rad per um.
    pub(crate) k0: f64,
    pub(crate) medium_index: f64,
}

impl Grid {
    /// Signed frequency index of FFT bin `i` of `n` (numpy's `fftfreq` times `n`).
    pub(crate) fn signed_bin(i: usize, n: usize) -> i64 {
        if i < n.div_ceil(2) {
            i as i64
        } else {
            i as i64 - n as i64
        }
    }

    /// Spatial frequency of column bin `p`, cycles per um.
    pub(crate) fn fx(&self, p: usize) -> f64 {
        Self::signed_bin(p, self.width) as f64 / (self.width as f64 * self.dx_um)
    }

    /// Spatial frequency of row bin `q`, cycles per um.
    pub(crate) fn fy(&self, q: usize) -> f64 {
        Self::signed_bin(q, self.height) as f64 / (self.height as f64 * self.dx_um)
    }

    /// Sample-plane x of column `j`, um (column `width / 2` is on the axis).
    pub(crate) fn x_um(&self, j: usize) -> f64 {
        (j as f64 - (self.width / 2) as f64) * self.dx_um
    }

    /// Sample-plane y of row `i`, um.
    pub(crate) fn y_um(&self, i: usize) -> f64 {
        (i as f64 - (self.height / 2) as f64) * self.dx_um
    }

    /// `2 pi (sqrt((n / lambda)^2 - f^2) - n / lambda)` for `f^2 = f2`, rad per um, or
    /// `None` for an evanescent wave.
    pub(crate) fn kz_shifted(&self, f2: f64) -> Option<f64> {
        let nl2 = self.n_over_lambda * self.n_over_lambda;
        if f2 > nl2 {
            return None;
        }
        // sqrt(a^2 - f^2) - a = -f^2 / (sqrt(a^2 - f^2) + a): no cancellation at small f.
        let root = (nl2 - f2).sqrt();
        Some(-2.0 * std::f64::consts::PI * f2 / (root + self.n_over_lambda))
    }

    /// The transfer function for a propagation by `dz_um` along the light over the
    /// whole grid, in transposed FFT order (`[p * height + q]`, as `Fft2::filter` takes
    /// it), divided by `width * height` so that filtering propagates without rescaling.
    pub(crate) fn transfer(&self, dz_um: f64) -> Vec<Complex32> {
        let norm = 1.0 / (self.width * self.height) as f64;
        let mut h = Vec::with_capacity(self.width * self.height);
        for p in 0..self.width {
            let fx = self.fx(p);
            for q in 0..self.height {
                let fy = self.fy(q);
                h.push(match self.kz_shifted(fx * fx + fy * fy) {
                    Some(kz) => {
                        let (s, c) = (kz * dz_um).sin_cos();
                        Complex32::new((c * norm) as f32, (s * norm) as f32)
                    }
                    None => Complex32::default(),
                });
            }
        }
        h
    }
}

/// Buffers one propagation needs besides the field.
#[derive(Clone)]
pub(crate) struct PropagationScratch {
    pub(crate) tmp: Vec<Complex32>,
    pub(crate) fft: Vec<Complex32>,
}

impl PropagationScratch {
    pub(crate) fn new(fft: &Fft2, len: usize) -> Self {
        Self {
            tmp: vec![Complex32::default(); len],
            fft: vec![Complex32::default(); fft.scratch_len()],
        }
    }
}

/// Propagates `field` (row-major) in place by the distance `transfer` was made for.
pub(crate) fn propagate(
    field: &mut [Complex32],
    transfer: &[Complex32],
    fft: &Fft2,
    scratch: &mut PropagationScratch,
) {
    fft.filter(field, transfer, &mut scratch.tmp, &mut scratch.fft);
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid(n: usize) -> Grid {
        Grid {
            width: n,
            height: n,
            dx_um: 0.1,
            n_over_lambda: 1.33 / 0.55,
            k0: 2.0 * std::f64::consts::PI / 0.55,
            medium_index: 1.33,
        }
    }

    /// A deterministic field whose spectrum lies well inside the propagating disc.
    fn band_limited(g: &Grid, fft: &Fft2) -> Vec<Complex32> {
        let n = g.width * g.height;
        let mut spec = vec![Complex32::default(); n];
        let cut = 0.8 * g.n_over_lambda;
        let mut state = 0x2545_f491_u32;
        for q in 0..g.height {
            for p in 0..g.width {
                state ^= state << 13;
                state ^= state >> 17;
                state ^= state << 5;
                let (fx, fy) = (g.fx(p), g.fy(q));
                if fx * fx + fy * fy < cut * cut {
                    let a = (state % 1000) as f32 / 1000.0;
                    spec[q * g.width + p] = Complex32::from_polar(a, state as f32 * 1e-3);
                }
            }
        }
        let mut s = PropagationScratch::new(fft, n);
        fft.inverse(&mut spec, &mut s.tmp, &mut s.fft);
        spec
    }

    #[test]
    fn propagation_conserves_energy_of_a_band_limited_field() {
        let g = grid(64);
        let fft = Fft2::new(64, 64);
        let mut field = band_limited(&g, &fft);
        let before: f64 = field.iter().map(|u| u.norm_sqr() as f64).sum();
        let mut s = PropagationScratch::new(&fft, field.len());
        for dz in [0.5, 5.0, -3.0] {
            propagate(&mut field, &g.transfer(dz), &fft, &mut s);
            let after: f64 = field.iter().map(|u| u.norm_sqr() as f64).sum();
            let rel = (after - before).abs() / before;
            assert!(rel < 1e-4, "dz {dz}: relative energy change {rel:e}");
        }
    }

    #[test]
    fn propagating_forward_and_back_restores_the_field() {
        let g = grid(32);
        let fft = Fft2::new(32, 32);
        let orig = band_limited(&g, &fft);
        let mut field = orig.clone();
        let mut s = PropagationScratch::new(&fft, field.len());
        propagate(&mut field, &g.transfer(7.0), &fft, &mut s);
        propagate(&mut field, &g.transfer(-7.0), &fft, &mut s);
        let err: f32 = field
            .iter()
            .zip(&orig)
            .map(|(a, b)| (a - b).norm())
            .fold(0.0, f32::max);
        let peak: f32 = orig.iter().map(|u| u.norm()).fold(0.0, f32::max);
        assert!(err < 1e-4 * peak, "max error {err} vs peak {peak}");
    }

    #[test]
    fn evanescent_waves_are_dropped() {
        let mut g = grid(16);
        g.dx_um = 0.05; // Nyquist 10 cycles/um > n / lambda = 2.42
        let h = g.transfer(1.0);
        // Column bin 8, row bin 0 is 8 / 0.8 = 10 cycles/um: evanescent.
        assert_eq!(h[8 * 16], Complex32::default());
        assert!(h[0].norm() > 0.0);
    }
}
