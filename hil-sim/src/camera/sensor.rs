//! The image sensor: illumination non-uniformity, photon shot noise, read noise, gain
//! and quantisation, from a seeded RNG.
//!
//! Owns turning a noise-free intensity (1 = unobstructed background) into a [`RawImage`]
//! (the sensor's gray values; the host's `Frame` adds time, truth and notes); knows
//! nothing about optics. Model (the linear camera model of the EMVA 1288
//! standard): the mean signal at a pixel is `mu_e = I * vignette * exposure * full_well`
//! electrons; the photon count is Poisson with that mean, and Gaussian read noise of
//! `read_noise_e` is added; the ADC has gain `full_well / (2^bits - 1)` electrons per
//! count, rounds, and clips to `0..=2^bits - 1`. At `mu_e >= 50` the Poisson count is
//! drawn from its Gaussian approximation (shot and read noise then make one normal of
//! variance `mu_e + read_noise^2`); its skewness there is below 0.15.

use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Poisson, StandardNormal};

use super::config::{BitDepth, CameraConfig};

/// One rendered camera frame, row-major gray values.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RawImage {
    /// Columns.
    pub width: u32,
    /// Rows.
    pub height: u32,
    /// 8, 12 or 16; every pixel is in `0..=2^bit_depth - 1`.
    pub bit_depth: u8,
    /// `pixels[y * width + x]`.
    pub pixels: Vec<u16>,
}

/// Mean electron count from which the Poisson draw uses its Gaussian approximation.
const GAUSSIAN_FROM_E: f32 = 50.0;

#[derive(Clone)]
pub(crate) struct Sensor {
    /// Electrons of the unobstructed background at the centre.
    background_e: f32,
    e_per_adu: f32,
    read_noise_e: f32,
    bit_depth: BitDepth,
}

impl Sensor {
    pub(crate) fn new(c: &CameraConfig) -> Self {
        Self {
            background_e: (c.exposure * c.full_well_e) as f32,
            e_per_adu: (c.full_well_e / f64::from(c.bit_depth.max_value())) as f32,
            read_noise_e: c.read_noise_e as f32,
            bit_depth: c.bit_depth,
        }
    }

    /// This sensor with its exposure scaled by `exposure_scale` (more electrons from the
    /// same light), its conversion gain by `gain` (fewer electrons per count) and read
    /// out at `bit_depth` (the full well then spans that ADC's range): a camera whose
    /// exposure time, gain or pixel format was changed.
    pub(crate) fn adjusted(
        c: &CameraConfig,
        exposure_scale: f64,
        gain: f64,
        bit_depth: BitDepth,
    ) -> Self {
        Self {
            background_e: (c.exposure * exposure_scale * c.full_well_e) as f32,
            e_per_adu: (c.full_well_e / f64::from(bit_depth.max_value()) / gain) as f32,
            read_noise_e: c.read_noise_e as f32,
            bit_depth,
        }
    }

    /// Exposes `intensity` (row-major, relative to the background) through `vignette`
    /// into `frame`, drawing noise from `seed`.
    pub(crate) fn expose(
        &self,
        intensity: &[f32],
        vignette: &[f32],
        width: usize,
        height: usize,
        seed: u64,
        frame: &mut RawImage,
    ) {
        let mut rng = SmallRng::seed_from_u64(seed);
        let max = f32::from(self.bit_depth.max_value());
        let inv_gain = 1.0 / self.e_per_adu;
        let read2 = self.read_noise_e * self.read_noise_e;
        frame.width = width as u32;
        frame.height = height as u32;
        frame.bit_depth = self.bit_depth.bits();
        frame.pixels.clear();
        frame.pixels.reserve(intensity.len());
        for (&i, &v) in intensity.iter().zip(vignette) {
            let mean = (i * v * self.background_e).max(0.0);
            let z: f32 = rng.sample(StandardNormal);
            let electrons = if mean >= GAUSSIAN_FROM_E {
                mean + (mean + read2).sqrt() * z
            } else {
                let shot = match Poisson::new(mean) {
                    Ok(p) => p.sample(&mut rng),
                    Err(_) => 0.0, // mean == 0: no photons
                };
                shot + self.read_noise_e * z
            };
            // Clamped first, so adding 0.5 and truncating rounds half away from zero as
            // `round` does, without its libm call.
            frame
                .pixels
                .push(((electrons * inv_gain).clamp(0.0, max) + 0.5) as u16);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame() -> RawImage {
        RawImage {
            width: 0,
            height: 0,
            bit_depth: 0,
            pixels: Vec::new(),
        }
    }

    #[test]
    fn noise_matches_shot_plus_read_variance() {
        let mut c = CameraConfig::oil_100x();
        c.bit_depth = BitDepth::Sixteen;
        c.full_well_e = 65535.0; // 1 e- per count
        c.exposure = 0.1;
        c.read_noise_e = 3.0;
        let s = Sensor::new(&c);
        let n = 200 * 200;
        let intensity = vec![1.0f32; n];
        let vig = vec![1.0f32; n];
        let mut f = frame();
        s.expose(&intensity, &vig, 200, 200, 7, &mut f);
        let mean = f.pixels.iter().map(|&p| p as f64).sum::<f64>() / n as f64;
        let var = f
            .pixels
            .iter()
            .map(|&p| (p as f64 - mean).powi(2))
            .sum::<f64>()
            / n as f64;
        let want_mean = 6553.5;
        let want_var = want_mean + 9.0 + 1.0 / 12.0;
        assert!((mean - want_mean).abs() < 2.0, "{mean}");
        assert!((var / want_var - 1.0).abs() < 0.03, "{var} vs {want_var}");
    }

    #[test]
    fn low_counts_are_poisson_and_frames_clip() {
        let mut c = CameraConfig::oil_100x();
        c.bit_depth = BitDepth::Twelve;
        c.full_well_e = 4095.0;
        c.exposure = 0.002; // 8.2 e-
        c.read_noise_e = 0.0;
        let s = Sensor::new(&c);
        let n = 100 * 100;
        let mut f = frame();
        s.expose(&vec![1.0; n], &vec![1.0; n], 100, 100, 1, &mut f);
        let mean = f.pixels.iter().map(|&p| p as f64).sum::<f64>() / n as f64;
        let var = f
            .pixels
            .iter()
            .map(|&p| (p as f64 - mean).powi(2))
            .sum::<f64>()
            / n as f64;
        assert!(
            (mean - 8.19).abs() < 0.15 && (var / mean - 1.0).abs() < 0.06,
            "{mean} {var}"
        );
        // Overexposed: everything clips at 4095.
        s.expose(&vec![1000.0; n], &vec![1.0; n], 100, 100, 1, &mut f);
        assert!(f.pixels.iter().all(|&p| p == 4095));
        assert_eq!(f.bit_depth, 12);
    }
}
