//! Camera configuration: the objective, the illumination and the sensor.
//!
//! Plain data with two presets (the papers' 100x oil and 4x air set-ups) and a
//! validator that names the first bad value. Nothing here computes optics.

use super::error::CameraError;

/// Bits per pixel of the camera's ADC; frames hold values `0..=2^bits - 1`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum BitDepth {
    /// 0..=255.
    Eight,
    /// 0..=4095.
    Twelve,
    /// 0..=65535.
    Sixteen,
}

impl BitDepth {
    /// The bit depth for `bits`, or an error for anything but 8, 12 and 16.
    pub fn from_bits(bits: u32) -> Result<Self, CameraError> {
        match bits {
            8 => Ok(Self::Eight),
            12 => Ok(Self::Twelve),
            16 => Ok(Self::Sixteen),
            other => Err(CameraError::UnsupportedBitDepth(other)),
        }
    }

    /// Number of bits, 8, 12 or 16.
    pub fn bits(self) -> u8 {
        match self {
            Self::Eight => 8,
            Self::Twelve => 12,
            Self::Sixteen => 16,
        }
    }

    /// Largest pixel value, `2^bits - 1`.
    pub fn max_value(self) -> u16 {
        match self {
            Self::Eight => 255,
            Self::Twelve => 4095,
            Self::Sixteen => u16::MAX,
        }
    }
}

/// Everything about the microscope and camera that does not depend on the scene.
///
/// Lengths are micrometres at the sample unless the name says otherwise. The
/// sample-plane sampling is `pixel_um / magnification` (6.5 um sCMOS pixels give
/// 65 nm at 100x and 1.625 um at 4x).
#[derive(Debug, Clone, PartialEq)]
pub struct CameraConfig {
    /// Frame width in pixels (the region of interest that is rendered).
    pub width_px: usize,
    /// Frame height in pixels.
    pub height_px: usize,
    /// Camera pixel pitch on the sensor, um.
    pub pixel_um: f64,
    /// Total magnification from sample to sensor.
    pub magnification: f64,
    /// Objective numerical aperture.
    pub na: f64,
    /// Refractive index of the objective's immersion (1.0 air, 1.515 oil); bounds `na`.
    pub immersion_index: f64,
    /// Refractive index of the medium around the object (1.33 water).
    pub medium_index: f64,
    /// Vacuum wavelength, um. Default 0.55 um: the peak of a halogen lamp behind a
    /// green filter, and of the eye's and a mono sensor's response, as in most
    /// brightfield set-ups; the papers do not state it.
    pub wavelength_um: f64,
    /// Condenser (illumination) numerical aperture; `<= na` (brightfield).
    pub condenser_na: f64,
    /// Source points sampling the condenser aperture (Köhler, Vogel spiral), 1..=64;
    /// 1 is coherent illumination. About a dozen keep strongly defocused images free of
    /// the copies a sparse source prints (see the renderer's illumination notes).
    pub source_points: usize,
    /// Full-well capacity, electrons; the ADC maps it to the largest pixel value.
    pub full_well_e: f64,
    /// Exposure: mean unobstructed background at the centre of the frame, as a fraction
    /// of the full well, in (0, 1].
    pub exposure: f64,
    /// Read noise, electrons RMS.
    pub read_noise_e: f64,
    /// ADC bit depth.
    pub bit_depth: BitDepth,
    /// Illumination fall-off at the frame corners as a fraction, in [0, 1): the
    /// illumination is `1 - vignetting * (r / r_corner)^2`.
    pub vignetting: f64,
    /// Worker threads per frame, 1 or 2. The result does not depend on it.
    pub threads: usize,
    /// Guard band, pixels simulated on every side of the frame and cropped away. The
    /// angular-spectrum propagation is periodic over the simulated field, so light that
    /// leaves one side re-enters at the other: an object that leaves the field (the
    /// pipette) would print its defocused edge onto the opposite side of the frame.
    /// Light from an object `dz` out of focus spreads `dz tan(asin(NA / n))`, so a guard
    /// band wider than that keeps the wrap-around out of the frame. 0 simulates exactly
    /// the frame (objects that stay inside it need no guard band).
    pub guard_px: usize,
}

impl CameraConfig {
    /// Paper 1's set-up: a 100x / NA 1.3 oil objective (Nikon Ti), water medium,
    /// 6.5 um camera pixels (65 nm at the sample), 256 x 256 ROI, condenser NA 0.5,
    /// 12 source points, 8-bit.
    pub fn oil_100x() -> Self {
        Self {
            width_px: 256,
            height_px: 256,
            pixel_um: 6.5,
            magnification: 100.0,
            na: 1.3,
            immersion_index: 1.515,
            medium_index: 1.33,
            wavelength_um: 0.55,
            condenser_na: 0.5,
            source_points: 12,
            full_well_e: 10_000.0,
            exposure: 0.6,
            read_noise_e: 6.0,
            bit_depth: BitDepth::Eight,
            vignetting: 0.08,
            threads: 2,
            guard_px: 0,
        }
    }

    /// Paper 2's set-up: a 4x / NA 0.13 air objective (Nikon Ti2), the pipette in
    /// water, 6.5 um pixels (1.625 um at the sample), 800 x 800 frame, condenser NA 0.1,
    /// 9 source points (fewer than the 100x preset's 12 to keep an 800 x 800 frame fast;
    /// 9 already keep the defocused pipette free of source copies), 8-bit, and an
    /// 80 px (130 um) guard band: the pipette leaves the field ~670 um above its tip, and
    /// at a tip defocus of +-120 um light from the body at the edge spreads < 80 um
    /// (NA 0.13 in water: tan = 0.098), so the simulated field is 960 x 960.
    pub fn air_4x() -> Self {
        Self {
            width_px: 800,
            height_px: 800,
            pixel_um: 6.5,
            magnification: 4.0,
            na: 0.13,
            immersion_index: 1.0,
            medium_index: 1.33,
            wavelength_um: 0.55,
            condenser_na: 0.1,
            source_points: 9,
            full_well_e: 10_000.0,
            exposure: 0.6,
            read_noise_e: 6.0,
            bit_depth: BitDepth::Eight,
            vignetting: 0.15,
            threads: 2,
            guard_px: 80,
        }
    }

    /// Sample-plane sampling, um per pixel.
    pub fn sample_um(&self) -> f64 {
        self.pixel_um / self.magnification
    }

    /// Depth of field, um, by the classical sum of the wave-optical and the
    /// detector-limited terms (Inoué): `lambda n / NA^2 + n e / (M NA)` with `n` the
    /// medium index and `e` the camera pixel. The 4x / 0.13 preset gives 59.9 um
    /// (paper 2 quotes 55.5 um), the 100x / 1.3 preset 0.50 um.
    pub fn depth_of_field_um(&self) -> f64 {
        let n = self.medium_index;
        self.wavelength_um * n / (self.na * self.na)
            + n * self.pixel_um / (self.magnification * self.na)
    }

    /// Checks every field, naming the first bad one.
    pub fn validate(&self) -> Result<(), CameraError> {
        check_size("camera.width_px", self.width_px)?;
        check_size("camera.height_px", self.height_px)?;
        positive("camera.pixel_um", self.pixel_um, "a finite length > 0 um")?;
        positive("camera.magnification", self.magnification, "finite and > 0")?;
        positive(
            "camera.wavelength_um",
            self.wavelength_um,
            "a finite length > 0 um",
        )?;
        in_range(
            "camera.immersion_index",
            self.immersion_index,
            1.0,
            3.0,
            "in [1, 3]",
        )?;
        in_range(
            "camera.medium_index",
            self.medium_index,
            1.0,
            3.0,
            "in [1, 3]",
        )?;
        if !(self.na.is_finite() && self.na > 0.0 && self.na <= self.immersion_index) {
            return Err(CameraError::InvalidParameter {
                name: "camera.na",
                value: self.na,
                expected: "in (0, immersion_index]",
            });
        }
        if !(self.condenser_na.is_finite()
            && self.condenser_na >= 0.0
            && self.condenser_na <= self.na)
        {
            return Err(CameraError::InvalidParameter {
                name: "camera.condenser_na",
                value: self.condenser_na,
                expected: "in [0, na] (a larger condenser NA is dark field)",
            });
        }
        if !(1..=64).contains(&self.source_points) {
            return Err(CameraError::InvalidParameter {
                name: "camera.source_points",
                value: self.source_points as f64,
                expected: "in 1..=64",
            });
        }
        positive("camera.full_well_e", self.full_well_e, "finite and > 0")?;
        if !(self.exposure.is_finite() && self.exposure > 0.0 && self.exposure <= 1.0) {
            return Err(CameraError::InvalidParameter {
                name: "camera.exposure",
                value: self.exposure,
                expected: "in (0, 1] (a fraction of the full well)",
            });
        }
        in_range(
            "camera.read_noise_e",
            self.read_noise_e,
            0.0,
            1e6,
            "finite and >= 0",
        )?;
        if !(self.vignetting.is_finite() && (0.0..1.0).contains(&self.vignetting)) {
            return Err(CameraError::InvalidParameter {
                name: "camera.vignetting",
                value: self.vignetting,
                expected: "in [0, 1)",
            });
        }
        if !(1..=2).contains(&self.threads) {
            return Err(CameraError::InvalidParameter {
                name: "camera.threads",
                value: self.threads as f64,
                expected: "1 or 2",
            });
        }
        if self.guard_px > MAX_SIDE_PX
            || self.width_px.max(self.height_px) + 2 * self.guard_px > MAX_SIDE_PX
        {
            return Err(CameraError::InvalidParameter {
                name: "camera.guard_px",
                value: self.guard_px as f64,
                expected: "small enough that the frame side + 2 x guard <= 4096 pixels",
            });
        }
        Ok(())
    }
}

/// Largest frame side the renderer accepts (memory: a few complex frames per source).
pub(crate) const MAX_SIDE_PX: usize = 4096;

fn check_size(name: &'static str, value: usize) -> Result<(), CameraError> {
    if (8..=MAX_SIDE_PX).contains(&value) {
        Ok(())
    } else {
        Err(CameraError::InvalidParameter {
            name,
            value: value as f64,
            expected: "in 8..=4096 pixels",
        })
    }
}

pub(crate) fn positive(
    name: &'static str,
    value: f64,
    expected: &'static str,
) -> Result<(), CameraError> {
    if value.is_finite() && value > 0.0 {
        Ok(())
    } else {
        Err(CameraError::InvalidParameter {
            name,
            value,
            expected,
        })
    }
}

pub(crate) fn in_range(
    name: &'static str,
    value: f64,
    lo: f64,
    hi: f64,
    expected: &'static str,
) -> Result<(), CameraError> {
    if value.is_finite() && value >= lo && value <= hi {
        Ok(())
    } else {
        Err(CameraError::InvalidParameter {
            name,
            value,
            expected,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_are_valid_and_sample_as_documented() {
        let oil = CameraConfig::oil_100x();
        oil.validate().unwrap();
        assert!((oil.sample_um() - 0.065).abs() < 1e-12);
        let air = CameraConfig::air_4x();
        air.validate().unwrap();
        assert!((air.sample_um() - 1.625).abs() < 1e-12);
        assert!((air.depth_of_field_um() - 59.9).abs() < 0.1);
    }

    #[test]
    fn bad_values_are_named() {
        let mut c = CameraConfig::oil_100x();
        c.na = 1.6;
        let e = c.validate().unwrap_err();
        assert!(e.to_string().contains("camera.na = 1.6"), "{e}");
        let mut c = CameraConfig::air_4x();
        c.condenser_na = 0.2;
        assert!(matches!(
            c.validate(),
            Err(CameraError::InvalidParameter {
                name: "camera.condenser_na",
                ..
            })
        ));
        let mut c = CameraConfig::air_4x();
        c.exposure = f64::NAN;
        assert!(c.validate().is_err());
        assert_eq!(
            BitDepth::from_bits(10),
            Err(CameraError::UnsupportedBitDepth(10))
        );
    }
}
