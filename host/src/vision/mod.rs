//! Vision: where the object is in a frame and how sharp it is.
//!
//! - [`image`]: the borrowed gray view every function here takes ([`GrayImage`],
//!   8- or 16-bit, with a row stride so that a crop is a view), and [`Roi`].
//! - [`focus`]: the nine focus measures of `../shared/spec/focus-measures.md`
//!   ([`measure_all`], [`FocusMeasures`]); the eight spatial ones in one pass
//!   (`row_pass.rs`: the exact integer sums), `spectral` by FFT (`spectral.rs`).
//! - [`entropy_map`](mod@entropy_map): entropy in a sliding window, as an image (paper 1, Fig. 11c).
//! - [`filter`]: the separable Gaussian filter.
//! - [`threshold`]: Otsu's threshold and the fixed level.
//! - [`centroid`]: 2D position (paper 1, "2D Position Estimation", eq. 1) and the
//!   [`RoiTracker`] that follows the object over a video and crops around it.
//!
//! This module owns pixel arithmetic only. It must not read files, know about
//! frame sources (it takes a borrowed view, whoever owns the pixels), talk to a
//! controller or estimate depth.

pub mod centroid;
pub mod entropy_map;
pub mod filter;
pub mod focus;
pub mod image;
mod row_pass;
mod spectral;
pub mod threshold;
pub mod tip;

#[cfg(test)]
mod test_images;

pub use centroid::{
    locate, Centroid, LocateConfig, Polarity, RoiTracker, Tracked, TrackerConfig, Weighting,
};
pub use entropy_map::{entropy_map, EntropyMap};
pub use filter::{gaussian_filter, FloatImage};
pub use focus::{
    entropy, measure_all, measure_spatial, spectral, FocusMeasure, FocusMeasures, FocusMeter,
    SpatialMeasures, UnknownMeasure,
};
pub use image::{GrayImage, Pixels, Roi, RoiParseError};
pub use threshold::{otsu_threshold, Threshold};
pub use tip::{locate_tip, Tip, TipConfig, TipError};

/// Why a vision function cannot give an answer. Every variant names the sizes or
/// values involved.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum VisionError {
    /// An image with no pixels.
    #[error("image is {width}x{height} px: it must have at least one row and one column")]
    EmptyImage {
        /// Width given, pixels.
        width: usize,
        /// Height given, pixels.
        height: usize,
    },
    /// A row stride shorter than a row.
    #[error("row stride {stride} is shorter than the width {width} px")]
    StrideTooSmall {
        /// Width, pixels.
        width: usize,
        /// Stride given, elements.
        stride: usize,
    },
    /// A pixel slice whose length does not match the geometry.
    #[error(
        "{width}x{height} px image with row stride {stride} needs {} pixels, got {got}",
        needed_pixels(*width, *height, *stride)
    )]
    PixelCount {
        /// Width, pixels.
        width: usize,
        /// Height, pixels.
        height: usize,
        /// Row stride, elements.
        stride: usize,
        /// Length of the slice given.
        got: usize,
    },
    /// A rectangle that is empty or does not lie inside the image.
    #[error("ROI {roi} (x,y,w,h) is empty or does not lie inside the {width}x{height} px image")]
    RoiOutside {
        /// The rectangle.
        roi: Roi,
        /// Image width, pixels.
        width: usize,
        /// Image height, pixels.
        height: usize,
    },
    /// An image with no interior, on which the focus measures are undefined.
    #[error(
        "image is {width}x{height} px: focus measures need at least 3x3 px (a 3x3 stencil \
         must fit); use a larger frame or ROI"
    )]
    TooSmall {
        /// Width, pixels.
        width: usize,
        /// Height, pixels.
        height: usize,
    },
    /// A Gaussian sigma that is negative, NaN or infinite.
    #[error("Gaussian sigma {sigma} px is not a finite number >= 0")]
    InvalidSigma {
        /// The sigma given, pixels.
        sigma: f64,
    },
    /// A sliding window that is even or zero.
    #[error("entropy window {size} px must be odd and at least 1 (e.g. 9)")]
    InvalidWindow {
        /// The window side given, pixels.
        size: usize,
    },
    /// A fixed threshold level that is NaN or infinite.
    #[error("threshold level {level} is not a finite number")]
    InvalidLevel {
        /// The level given, gray values.
        level: f64,
    },
    /// Segmentation left no object pixels (or only pixels of zero weight).
    #[error(
        "no object found in {roi} (x,y,w,h): the segmentation is empty; check the \
         polarity (bright / dark object) or the threshold level"
    )]
    NoObject {
        /// The search rectangle, frame coordinates.
        roi: Roi,
    },
    /// A tracking crop larger than the frame.
    #[error(
        "crop {crop_width}x{crop_height} px is larger than the {width}x{height} px frame; \
         choose a smaller crop"
    )]
    CropTooLarge {
        /// Crop width, pixels.
        crop_width: usize,
        /// Crop height, pixels.
        crop_height: usize,
        /// Frame width, pixels.
        width: usize,
        /// Frame height, pixels.
        height: usize,
    },
}

fn needed_pixels(width: usize, height: usize, stride: usize) -> String {
    height
        .saturating_sub(1)
        .checked_mul(stride)
        .and_then(|n| n.checked_add(width))
        .map_or_else(|| "more than usize::MAX".to_owned(), |n| n.to_string())
}
