//! 2D position (paper 1, "2D Position Estimation"): inside a bounding box, a
//! Gaussian filter, a threshold segmentation and the centroid of eq. (1),
//!
//! ```text
//! x_c = sum C(x,y) x / sum C(x,y),   y_c = sum C(x,y) y / sum C(x,y)      (1)
//! ```
//!
//! summed over the segmented object; and the [`RoiTracker`] that, over a video,
//! follows the centroid and crops each frame to a fixed size centred on it.
//!
//! Choices the paper leaves open, made here:
//! - `C(x, y)` is measured on the *filtered* image (the segmentation is made on
//!   it too).
//! - By default ([`Weighting::Contrast`]) `C` is the gray level counted from the
//!   threshold, `C = |I_f - t|`: eq. (1) with the level `t` as the zero. With
//!   the raw gray level ([`Weighting::Gray`], eq. (1) to the letter) the object's
//!   edge pixels weigh about `t` each, and which of them the threshold keeps
//!   follows the pixel grid, not the object: on a 4 px blob that biases the
//!   centroid by up to ~0.07 px. Counted from `t`, the weights fall to 0 at the
//!   edge and the bias goes (well under 0.05 px in the tests below).
//! - For a dark object on a bright background (bright-field microscopy, and the
//!   simulated rig) [`Weighting::Gray`] inverts the level, `C = max - I_f` with
//!   `max` the largest value of the pixel type, so that the darkest pixels weigh
//!   most.
//! - The paper's text also speaks of "the center of mass of this binary image":
//!   [`Weighting::Binary`] gives that.
//! - Coordinates are pixel centres: column `x` spans `x - 0.5 .. x + 0.5`, in
//!   the coordinates of the whole frame.
//!
//! This module does not measure focus; the crop it returns is what the focus
//! measures ([`super::focus`]) are computed on.

use super::filter::gaussian_filter;
use super::image::{GrayImage, Roi};
use super::threshold::Threshold;
use super::VisionError;

/// Which side of the threshold the object is on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Polarity {
    /// Darker than the background (bright-field; the simulated rig's scenes).
    #[default]
    Dark,
    /// Brighter than the background (fluorescence, dark-field).
    Bright,
}

/// What each object pixel weighs in eq. (1) (see the module doc).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Weighting {
    /// The filtered gray level counted from the threshold, `|I_f - t|`: weights
    /// fall to zero at the object's edge, so the mask's pixel grid biases the
    /// result least.
    #[default]
    Contrast,
    /// Eq. (1) to the letter: the filtered gray level (inverted for a dark object).
    Gray,
    /// The binary mask's centre of mass: every object pixel weighs 1.
    Binary,
}

/// How [`locate`] finds the object.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LocateConfig {
    /// Standard deviation of the Gaussian filter, pixels (0: no filtering).
    pub sigma_px: f64,
    /// Segmentation level: Otsu's by default.
    pub threshold: Threshold,
    /// Which side of the level is the object.
    pub polarity: Polarity,
    /// Pixel weights of eq. (1).
    pub weighting: Weighting,
}

impl Default for LocateConfig {
    fn default() -> Self {
        LocateConfig {
            sigma_px: 2.0,
            threshold: Threshold::Otsu,
            polarity: Polarity::Dark,
            weighting: Weighting::Contrast,
        }
    }
}

/// Where the object is.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Centroid {
    /// Column of the centroid, pixels, frame coordinates (pixel centres at integers).
    pub x: f64,
    /// Row of the centroid, pixels, frame coordinates.
    pub y: f64,
    /// Object pixels in the segmentation.
    pub area_px: usize,
    /// `sum C(x, y)` over the object (the denominator of eq. 1).
    pub mass: f64,
    /// The segmentation level used, gray values of the filtered image.
    pub level: f32,
    /// The rectangle searched, frame coordinates.
    pub search: Roi,
}

/// The object's centroid in `img`, searched inside `search` (frame coordinates;
/// the whole frame if `None`).
///
/// Errors: `search` outside the frame, a bad sigma or level, or an empty
/// segmentation ([`VisionError::NoObject`], also for a search region of one
/// gray level, which Otsu cannot split).
pub fn locate(
    img: &GrayImage,
    search: Option<Roi>,
    cfg: &LocateConfig,
) -> Result<Centroid, VisionError> {
    let roi = search.unwrap_or_else(|| img.bounds());
    let view = img.crop(roi)?;
    let filtered = gaussian_filter(&view, cfg.sigma_px)?;
    let no_object = VisionError::NoObject { roi };
    // One gray level has nothing for Otsu to split (the filter's rounding would
    // otherwise leave a few ulp of "contrast" to split).
    if cfg.threshold == Threshold::Otsu && is_constant(&view) {
        return Err(no_object);
    }
    let level = cfg
        .threshold
        .level(&filtered.data)?
        .ok_or(no_object.clone())?;
    let max = f32::from(img.type_max());

    let (mut mass, mut mx, mut my, mut area) = (0.0f64, 0.0f64, 0.0f64, 0usize);
    for y in 0..filtered.height {
        let (mut row_mass, mut row_mx) = (0.0f64, 0.0f64);
        for (x, &v) in filtered.row(y).iter().enumerate() {
            let object = match cfg.polarity {
                Polarity::Bright => v >= level,
                Polarity::Dark => v < level,
            };
            if !object {
                continue;
            }
            let c = match (cfg.weighting, cfg.polarity) {
                (Weighting::Gray, Polarity::Bright) => v,
                (Weighting::Gray, Polarity::Dark) => max - v,
                (Weighting::Binary, _) => 1.0,
                (Weighting::Contrast, _) => (v - level).abs(),
            };
            let c = f64::from(c);
            area += 1;
            row_mass += c;
            row_mx += c * x as f64;
        }
        mass += row_mass;
        mx += row_mx;
        my += row_mass * y as f64;
    }
    if area == 0 || mass <= 0.0 {
        return Err(no_object);
    }
    Ok(Centroid {
        x: roi.x as f64 + mx / mass,
        y: roi.y as f64 + my / mass,
        area_px: area,
        mass,
        level,
        search: roi,
    })
}

/// Whether every pixel of `img` has the same value.
fn is_constant(img: &GrayImage) -> bool {
    let first = img.get(0, 0);
    (0..img.height()).all(|y| match (img.row_u8(y), img.row_u16(y)) {
        (Some(r), _) => r.iter().all(|&v| Some(u16::from(v)) == first),
        (_, Some(r)) => r.iter().all(|&v| Some(v) == first),
        _ => true,
    })
}

/// How a [`RoiTracker`] follows the object.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackerConfig {
    /// Width of the crop around the object, pixels (paper 1: 256).
    pub crop_width: usize,
    /// Height of the crop around the object, pixels (paper 1: 256).
    pub crop_height: usize,
    /// Where to look in the first frame (the paper's manually placed bounding
    /// box); the whole frame if `None`.
    pub initial: Option<Roi>,
    /// How the object is found in the search region.
    pub locate: LocateConfig,
}

impl Default for TrackerConfig {
    fn default() -> Self {
        TrackerConfig {
            crop_width: 256,
            crop_height: 256,
            initial: None,
            locate: LocateConfig::default(),
        }
    }
}

/// One tracked frame: where the object is and the crop around it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tracked<'a> {
    /// The object's centroid, frame coordinates.
    pub centroid: Centroid,
    /// The crop, frame coordinates.
    pub crop: Roi,
    /// The crop as a view into the frame.
    pub image: GrayImage<'a>,
}

/// Follows an object over a video: each frame is searched in the previous
/// frame's crop (the first in [`TrackerConfig::initial`]), and cropped to
/// `crop_width x crop_height` centred on the new centroid.
///
/// Borders: the crop never leaves the frame. Where a centred crop would stick
/// out it is shifted inwards, so near a border the object is off centre in the
/// crop (by as much as the crop was shifted) but the crop keeps its size, and
/// every frame of the video gives a crop of the same size.
///
/// A frame in which the object is not found is an error and leaves the tracker
/// as it was: the next frame is searched where the last object was.
#[derive(Debug, Clone)]
pub struct RoiTracker {
    cfg: TrackerConfig,
    search: Option<Roi>,
}

impl RoiTracker {
    /// A tracker that has seen no frame yet.
    pub fn new(cfg: TrackerConfig) -> Self {
        RoiTracker {
            search: cfg.initial,
            cfg,
        }
    }

    /// Where the next frame will be searched (`None`: the whole frame).
    pub fn search_region(&self) -> Option<Roi> {
        self.search
    }

    /// Finds the object in `frame` and crops around it.
    pub fn track<'a>(&mut self, frame: &GrayImage<'a>) -> Result<Tracked<'a>, VisionError> {
        let (w, h) = (frame.width(), frame.height());
        let (cw, ch) = (self.cfg.crop_width, self.cfg.crop_height);
        let too_large = VisionError::CropTooLarge {
            crop_width: cw,
            crop_height: ch,
            width: w,
            height: h,
        };
        let centroid = locate(frame, self.search, &self.cfg.locate)?;
        let crop = Roi::centred_clamped(centroid.x, centroid.y, cw, ch, w, h).ok_or(too_large)?;
        self.search = Some(crop);
        Ok(Tracked {
            centroid,
            crop,
            image: frame.crop(crop)?,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A Gaussian spot on a flat background, gray values (8-bit).
    #[derive(Clone, Copy)]
    struct Spot {
        /// Centre, pixels.
        centre: (f64, f64),
        /// Standard deviation, pixels.
        sigma: f64,
        /// Background level.
        background: f64,
        /// Peak above the background (negative: a dark spot).
        peak: f64,
    }

    /// A `w x h` 8-bit frame of `spot` with seeded noise of +-`noise` gray values.
    fn blob(w: usize, h: usize, spot: Spot, noise: f64, seed: u64) -> Vec<u8> {
        let mut rng = crate::rng::Lcg::new(seed);
        let (cx, cy) = spot.centre;
        let mut px = Vec::with_capacity(w * h);
        for y in 0..h {
            for x in 0..w {
                let r2 = (x as f64 - cx).powi(2) + (y as f64 - cy).powi(2);
                let n = (rng.next_f64() * 2.0 - 1.0) * noise;
                let v =
                    spot.background + spot.peak * (-r2 / (2.0 * spot.sigma * spot.sigma)).exp() + n;
                px.push(v.round().clamp(0.0, 255.0) as u8);
            }
        }
        px
    }

    /// A spot at `centre` of `sigma` px, `background` and `peak` gray values.
    fn spot(centre: (f64, f64), sigma: f64, background: f64, peak: f64) -> Spot {
        Spot {
            centre,
            sigma,
            background,
            peak,
        }
    }

    #[test]
    fn centroid_of_a_bright_blob_is_within_0_05_px() {
        let cfg = LocateConfig {
            polarity: Polarity::Bright,
            ..LocateConfig::default()
        };
        for (i, centre) in [(40.3, 27.8), (31.0, 30.5), (25.77, 36.12)]
            .into_iter()
            .enumerate()
        {
            let px = blob(64, 64, spot(centre, 4.0, 20.0, 200.0), 0.0, i as u64);
            let img = GrayImage::new_u8(64, 64, &px).unwrap();
            let c = locate(&img, None, &cfg).unwrap();
            assert!(
                (c.x - centre.0).abs() < 0.05 && (c.y - centre.1).abs() < 0.05,
                "{c:?} vs {centre:?}"
            );
            // Eq. (1) to the letter: the mask's pixel grid shows (see the module doc).
            let gray = LocateConfig {
                weighting: Weighting::Gray,
                ..cfg
            };
            let g = locate(&img, None, &gray).unwrap();
            assert!(
                (g.x - centre.0).abs() < 0.1 && (g.y - centre.1).abs() < 0.1,
                "{g:?} vs {centre:?}"
            );
        }
    }

    #[test]
    fn centroid_of_a_dark_noisy_blob_in_a_box_is_within_0_05_px() {
        let centre = (150.4, 90.6);
        let px = blob(256, 192, spot(centre, 5.0, 200.0, -150.0), 6.0, 7);
        let img = GrayImage::new_u8(256, 192, &px).unwrap();
        let search = Roi::new(110, 50, 80, 80);
        let c = locate(&img, Some(search), &LocateConfig::default()).unwrap();
        assert!(
            (c.x - centre.0).abs() < 0.05 && (c.y - centre.1).abs() < 0.05,
            "{c:?}"
        );
        assert_eq!(c.search, search);
        assert!(c.area_px > 20 && c.mass > 0.0);
        // The binary centre of mass is close too, if less exact.
        let cfg = LocateConfig {
            weighting: Weighting::Binary,
            ..LocateConfig::default()
        };
        let b = locate(&img, Some(search), &cfg).unwrap();
        assert!(
            (b.x - centre.0).abs() < 0.25 && (b.y - centre.1).abs() < 0.25,
            "{b:?}"
        );
    }

    #[test]
    fn fixed_level_and_16_bit_frames() {
        let centre = (20.25, 11.5);
        let px8 = blob(40, 24, spot(centre, 3.0, 10.0, 240.0), 0.0, 1);
        let px: Vec<u16> = px8.iter().map(|&v| u16::from(v) * 256).collect();
        let img = GrayImage::new_u16(40, 24, &px).unwrap();
        let cfg = LocateConfig {
            threshold: Threshold::Fixed(20000.0),
            polarity: Polarity::Bright,
            weighting: Weighting::Contrast,
            ..LocateConfig::default()
        };
        let c = locate(&img, None, &cfg).unwrap();
        assert_eq!(c.level, 20000.0);
        assert!(
            (c.x - centre.0).abs() < 0.05 && (c.y - centre.1).abs() < 0.05,
            "{c:?}"
        );
    }

    #[test]
    fn nothing_to_find_is_an_error() {
        let px = vec![100u8; 32 * 32];
        let img = GrayImage::new_u8(32, 32, &px).unwrap();
        let e = locate(&img, None, &LocateConfig::default()).unwrap_err();
        assert_eq!(e, VisionError::NoObject { roi: img.bounds() });
        assert!(e.to_string().contains("0,0,32,32"));
        let cfg = LocateConfig {
            threshold: Threshold::Fixed(50.0),
            ..LocateConfig::default()
        };
        assert!(matches!(
            locate(&img, None, &cfg),
            Err(VisionError::NoObject { .. })
        ));
        assert!(matches!(
            locate(&img, Some(Roi::new(20, 20, 20, 5)), &cfg),
            Err(VisionError::RoiOutside { .. })
        ));
    }

    #[test]
    fn tracker_follows_a_moving_blob_and_keeps_the_crop_size() {
        let (w, h) = (320, 240);
        let cfg = TrackerConfig {
            crop_width: 96,
            crop_height: 64,
            initial: Some(Roi::new(20, 100, 80, 80)),
            locate: LocateConfig::default(),
        };
        let mut tracker = RoiTracker::new(cfg);
        assert_eq!(tracker.search_region(), cfg.initial);
        // A second, identical blob far away must never be picked up.
        let mut clamped = 0;
        for k in 0..40 {
            let t = k as f64;
            let centre = (60.0 + 5.8 * t, 140.0 - 2.25 * t + 8.0 * (t / 5.0).sin());
            let mut px = blob(w, h, spot(centre, 4.0, 220.0, -160.0), 4.0, 100 + k);
            let decoy = blob(w, h, spot((30.0, 30.0), 4.0, 220.0, -160.0), 0.0, 0);
            for (p, d) in px.iter_mut().zip(&decoy) {
                *p = (*p).min(*d);
            }
            let frame = GrayImage::new_u8(w, h, &px).unwrap();
            let tr = tracker.track(&frame).unwrap();
            let c = tr.centroid;
            assert!(
                (c.x - centre.0).abs() < 0.1 && (c.y - centre.1).abs() < 0.1,
                "frame {k}: {c:?} vs {centre:?}"
            );
            assert_eq!((tr.image.width(), tr.image.height()), (96, 64));
            assert!(tr.crop.fits_in(w, h));
            // Centred unless clamped at the right border.
            let crop_centre_x = tr.crop.x as f64 + 47.5;
            if tr.crop.x + 96 < w {
                assert!((crop_centre_x - c.x).abs() <= 0.5, "frame {k}: {tr:?}");
            } else {
                assert!(c.x > crop_centre_x - 0.5, "frame {k}: {tr:?}");
                clamped += 1;
            }
            assert_eq!(tr.image.get(0, 0), frame.get(tr.crop.x, tr.crop.y));
            assert_eq!(tracker.search_region(), Some(tr.crop));
        }
        assert!(clamped > 0, "the path must reach the border");
    }

    #[test]
    fn tracker_errors_leave_its_state() {
        let px = blob(64, 64, spot((30.0, 30.0), 3.0, 200.0, -150.0), 0.0, 0);
        let frame = GrayImage::new_u8(64, 64, &px).unwrap();
        let mut big = RoiTracker::new(TrackerConfig::default());
        assert!(matches!(
            big.track(&frame),
            Err(VisionError::CropTooLarge { .. })
        ));
        let mut t = RoiTracker::new(TrackerConfig {
            crop_width: 32,
            crop_height: 32,
            ..TrackerConfig::default()
        });
        let first = t.track(&frame).unwrap();
        let flat = vec![200u8; 64 * 64];
        let empty = GrayImage::new_u8(64, 64, &flat).unwrap();
        assert!(t.track(&empty).is_err());
        assert_eq!(t.search_region(), Some(first.crop));
    }
}
