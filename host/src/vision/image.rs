//! A borrowed gray image view ([`GrayImage`]) and the rectangles cut out of it
//! ([`Roi`]).
//!
//! A view is `height` rows of `width` pixels, row `y` starting at `y * stride` in
//! the borrowed slice, so that a crop is a view into the same memory (no copy).
//! This module owns the geometry and its checks; it knows nothing of files or of
//! what the pixels mean.

use std::fmt;
use std::str::FromStr;

use super::VisionError;

/// Borrowed gray pixels, row-major, top row first (rows `stride` apart).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pixels<'a> {
    /// One byte per pixel.
    U8(&'a [u8]),
    /// Two bytes per pixel (12-bit cameras fill the low 12 bits).
    U16(&'a [u16]),
}

impl Pixels<'_> {
    /// Number of elements in the borrowed slice (not necessarily `width * height`:
    /// a crop borrows the rows of its parent).
    pub fn len(&self) -> usize {
        match self {
            Pixels::U8(p) => p.len(),
            Pixels::U16(p) => p.len(),
        }
    }

    /// Whether the slice is empty.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Bits of the container: 8 or 16.
    pub fn container_bits(&self) -> u8 {
        match self {
            Pixels::U8(_) => 8,
            Pixels::U16(_) => 16,
        }
    }
}

/// A borrowed gray image (or a window into one): `width x height` pixels whose
/// rows are `stride` elements apart.
///
/// Invariants, checked by every constructor: `width >= 1`, `height >= 1`,
/// `stride >= width`, and the slice holds at least `(height - 1) * stride + width`
/// elements, so every row is in bounds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct GrayImage<'a> {
    width: usize,
    height: usize,
    stride: usize,
    pixels: Pixels<'a>,
}

impl<'a> GrayImage<'a> {
    /// A `width x height` 8-bit image whose `pixels` are exactly `width * height`
    /// bytes, row-major.
    pub fn new_u8(width: usize, height: usize, pixels: &'a [u8]) -> Result<Self, VisionError> {
        Self::checked(width, height, width, Pixels::U8(pixels), true)
    }

    /// A `width x height` 16-bit image whose `pixels` are exactly `width * height`
    /// values, row-major.
    pub fn new_u16(width: usize, height: usize, pixels: &'a [u16]) -> Result<Self, VisionError> {
        Self::checked(width, height, width, Pixels::U16(pixels), true)
    }

    /// A view whose rows are `stride` elements apart (the slice may end right
    /// after the last row's last pixel).
    pub fn with_stride(
        width: usize,
        height: usize,
        stride: usize,
        pixels: Pixels<'a>,
    ) -> Result<Self, VisionError> {
        Self::checked(width, height, stride, pixels, false)
    }

    fn checked(
        width: usize,
        height: usize,
        stride: usize,
        pixels: Pixels<'a>,
        exact: bool,
    ) -> Result<Self, VisionError> {
        if width == 0 || height == 0 {
            return Err(VisionError::EmptyImage { width, height });
        }
        if stride < width {
            return Err(VisionError::StrideTooSmall { width, stride });
        }
        let needed = (height - 1)
            .checked_mul(stride)
            .and_then(|n| n.checked_add(width));
        let ok = match needed {
            Some(n) if exact => pixels.len() == n,
            Some(n) => pixels.len() >= n,
            None => false,
        };
        if !ok {
            return Err(VisionError::PixelCount {
                width,
                height,
                stride,
                got: pixels.len(),
            });
        }
        Ok(GrayImage {
            width,
            height,
            stride,
            pixels,
        })
    }

    /// Width, pixels.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Height, pixels.
    pub fn height(&self) -> usize {
        self.height
    }

    /// Distance between the starts of two rows, elements.
    pub fn stride(&self) -> usize {
        self.stride
    }

    /// Number of pixels, `width * height`.
    pub fn len(&self) -> usize {
        self.width * self.height
    }

    /// Always false: a view has at least one pixel (kept for clippy's `len` rule).
    pub fn is_empty(&self) -> bool {
        false
    }

    /// The borrowed pixels (with the parent's rows where this is a crop).
    pub fn pixels(&self) -> Pixels<'a> {
        self.pixels
    }

    /// The whole image as a rectangle at the origin.
    pub fn bounds(&self) -> Roi {
        Roi {
            x: 0,
            y: 0,
            width: self.width,
            height: self.height,
        }
    }

    /// Largest value of the pixel type: 255 or 65535.
    pub fn type_max(&self) -> u16 {
        match self.pixels {
            Pixels::U8(_) => u16::from(u8::MAX),
            Pixels::U16(_) => u16::MAX,
        }
    }

    /// The pixel at column `x`, row `y` as a `u16`, or `None` outside the view.
    pub fn get(&self, x: usize, y: usize) -> Option<u16> {
        if x >= self.width || y >= self.height {
            return None;
        }
        let i = y * self.stride + x;
        match self.pixels {
            Pixels::U8(p) => p.get(i).map(|&v| u16::from(v)),
            Pixels::U16(p) => p.get(i).copied(),
        }
    }

    /// A view of the rectangle `roi` (coordinates relative to this view). The
    /// rectangle must be non-empty and lie inside the view.
    pub fn crop(&self, roi: Roi) -> Result<GrayImage<'a>, VisionError> {
        if !roi.fits_in(self.width, self.height) {
            return Err(VisionError::RoiOutside {
                roi,
                width: self.width,
                height: self.height,
            });
        }
        let start = roi.y * self.stride + roi.x;
        // In bounds: `fits_in` and the view's invariant.
        let end = start + (roi.height - 1) * self.stride + roi.width;
        let pixels = match self.pixels {
            Pixels::U8(p) => Pixels::U8(&p[start..end]),
            Pixels::U16(p) => Pixels::U16(&p[start..end]),
        };
        Self::with_stride(roi.width, roi.height, self.stride, pixels)
    }

    /// Row `y` of an 8-bit view (`width` bytes), or `None` for a 16-bit view or a
    /// row outside.
    pub fn row_u8(&self, y: usize) -> Option<&'a [u8]> {
        match self.pixels {
            Pixels::U8(p) if y < self.height => Some(&p[y * self.stride..][..self.width]),
            _ => None,
        }
    }

    /// Row `y` of a 16-bit view (`width` values), or `None` for an 8-bit view or a
    /// row outside.
    pub fn row_u16(&self, y: usize) -> Option<&'a [u16]> {
        match self.pixels {
            Pixels::U16(p) if y < self.height => Some(&p[y * self.stride..][..self.width]),
            _ => None,
        }
    }

    /// The rows of the view in the concrete pixel type.
    pub(crate) fn rows(&self) -> RowsView<'a> {
        match self.pixels {
            Pixels::U8(p) => RowsView::U8(Rows::new(p, self.width, self.height, self.stride)),
            Pixels::U16(p) => RowsView::U16(Rows::new(p, self.width, self.height, self.stride)),
        }
    }

    /// The pixels as `f32`, row-major, `width * height` of them (no scaling).
    pub fn to_f32(&self) -> Vec<f32> {
        let mut out = Vec::with_capacity(self.len());
        match self.rows() {
            RowsView::U8(r) => {
                (0..r.height).for_each(|y| out.extend(r.row(y).iter().map(|&v| f32::from(v))))
            }
            RowsView::U16(r) => {
                (0..r.height).for_each(|y| out.extend(r.row(y).iter().map(|&v| f32::from(v))))
            }
        }
        out
    }
}

/// Rows of one pixel type, for the kernels (`row(y)` is exactly `width` long).
#[derive(Debug, Clone, Copy)]
pub(crate) struct Rows<'a, T> {
    data: &'a [T],
    pub(crate) width: usize,
    pub(crate) height: usize,
    stride: usize,
}

impl<'a, T> Rows<'a, T> {
    fn new(data: &'a [T], width: usize, height: usize, stride: usize) -> Self {
        Rows {
            data,
            width,
            height,
            stride,
        }
    }

    /// Row `y`; `y < height` (the view's invariant makes the slice in bounds).
    #[inline(always)]
    pub(crate) fn row(&self, y: usize) -> &'a [T] {
        &self.data[y * self.stride..][..self.width]
    }
}

/// [`Rows`] of whichever pixel type the view holds.
#[derive(Debug, Clone, Copy)]
pub(crate) enum RowsView<'a> {
    U8(Rows<'a, u8>),
    U16(Rows<'a, u16>),
}

/// An axis-aligned rectangle of pixels: columns `x..x + width`, rows
/// `y..y + height`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize)]
pub struct Roi {
    /// Left column, pixels.
    pub x: usize,
    /// Top row, pixels.
    pub y: usize,
    /// Width, pixels.
    pub width: usize,
    /// Height, pixels.
    pub height: usize,
}

impl Roi {
    /// The rectangle at `(x, y)` of `width x height` pixels.
    pub const fn new(x: usize, y: usize, width: usize, height: usize) -> Self {
        Roi {
            x,
            y,
            width,
            height,
        }
    }

    /// Whether the rectangle is non-empty and lies inside a `width x height` image.
    pub fn fits_in(&self, width: usize, height: usize) -> bool {
        self.width > 0
            && self.height > 0
            && self.x.checked_add(self.width).is_some_and(|r| r <= width)
            && self.y.checked_add(self.height).is_some_and(|b| b <= height)
    }

    /// The `width x height` rectangle centred as nearly as possible on
    /// `(cx, cy)` (pixel centres at integer coordinates) and shifted, where it
    /// would stick out, to lie inside a `frame_width x frame_height` image.
    /// `None` if it is larger than the image.
    pub fn centred_clamped(
        cx: f64,
        cy: f64,
        width: usize,
        height: usize,
        frame_width: usize,
        frame_height: usize,
    ) -> Option<Roi> {
        if width == 0 || height == 0 || width > frame_width || height > frame_height {
            return None;
        }
        let x = clamp_start(cx, width, frame_width);
        let y = clamp_start(cy, height, frame_height);
        Some(Roi {
            x,
            y,
            width,
            height,
        })
    }
}

/// First index of a `len`-long window centred on `c`, clamped into `0..=total-len`.
fn clamp_start(c: f64, len: usize, total: usize) -> usize {
    // A window of `len` pixels centred on `c` covers `c - (len-1)/2 ..= c + (len-1)/2`.
    let start = (c - (len as f64 - 1.0) / 2.0).round();
    let max = (total - len) as f64;
    // NaN (never produced by the centroid) clamps to 0.
    start.clamp(0.0, max) as usize
}

impl fmt::Display for Roi {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{},{},{},{}", self.x, self.y, self.width, self.height)
    }
}

/// Why a `x,y,w,h` rectangle does not parse.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error(
    "ROI `{input}` is not `x,y,w,h` (four non-negative integers, pixels, e.g. `64,32,256,256`)"
)]
pub struct RoiParseError {
    /// What was given.
    pub input: String,
}

impl FromStr for Roi {
    type Err = RoiParseError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let err = || RoiParseError {
            input: s.to_owned(),
        };
        let mut parts = s.split(',').map(|p| p.trim().parse::<usize>());
        let mut next = || parts.next().ok_or_else(err)?.map_err(|_| err());
        let roi = Roi::new(next()?, next()?, next()?, next()?);
        if parts.next().is_some() {
            return Err(err());
        }
        Ok(roi)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn constructors_check_the_pixel_count() {
        let px = [0u8; 12];
        assert!(GrayImage::new_u8(4, 3, &px).is_ok());
        assert_eq!(
            GrayImage::new_u8(4, 4, &px),
            Err(VisionError::PixelCount {
                width: 4,
                height: 4,
                stride: 4,
                got: 12
            })
        );
        assert!(matches!(
            GrayImage::new_u8(0, 3, &px),
            Err(VisionError::EmptyImage { .. })
        ));
        let px16 = [0u16; 11];
        assert!(GrayImage::new_u16(4, 3, &px16).is_err());
        assert!(GrayImage::with_stride(3, 3, 4, Pixels::U16(&px16)).is_ok());
        assert!(matches!(
            GrayImage::with_stride(5, 2, 4, Pixels::U16(&px16)),
            Err(VisionError::StrideTooSmall { .. })
        ));
        // Overflowing sizes are an error, not a panic.
        assert!(GrayImage::with_stride(usize::MAX, 3, usize::MAX, Pixels::U8(&px)).is_err());
    }

    #[test]
    fn crop_is_a_view_with_the_parent_stride() {
        let px: Vec<u8> = (0..30).collect();
        let img = GrayImage::new_u8(6, 5, &px).unwrap();
        let c = img.crop(Roi::new(2, 1, 3, 4)).unwrap();
        assert_eq!((c.width(), c.height(), c.stride()), (3, 4, 6));
        assert_eq!(c.get(0, 0), Some(8));
        assert_eq!(c.get(2, 3), Some(4 * 6 + 4));
        assert_eq!(c.get(3, 0), None);
        assert_eq!(c.row_u8(1), Some(&px[14..17]));
        // A crop of a crop.
        let cc = c.crop(Roi::new(1, 1, 2, 2)).unwrap();
        assert_eq!(cc.get(0, 0), Some(15));
        assert_eq!(cc.to_f32(), vec![15.0, 16.0, 21.0, 22.0]);
        assert!(matches!(
            img.crop(Roi::new(4, 0, 3, 1)),
            Err(VisionError::RoiOutside { .. })
        ));
        assert!(img.crop(Roi::new(0, 0, 0, 1)).is_err());
        assert!(img.crop(Roi::new(usize::MAX, 0, 2, 1)).is_err());
    }

    #[test]
    fn roi_parses_and_prints() {
        assert_eq!("1,2,30,40".parse::<Roi>(), Ok(Roi::new(1, 2, 30, 40)));
        assert_eq!(" 1, 2 ,3,4".parse::<Roi>(), Ok(Roi::new(1, 2, 3, 4)));
        for bad in ["", "1,2,3", "1,2,3,4,5", "-1,2,3,4", "a,b,c,d", "1.5,2,3,4"] {
            let e = bad.parse::<Roi>().unwrap_err();
            assert!(e.to_string().contains("x,y,w,h"), "{bad}: {e}");
        }
        assert_eq!(Roi::new(1, 2, 3, 4).to_string(), "1,2,3,4");
    }

    #[test]
    fn centred_roi_is_clamped_at_the_borders() {
        // Centre of an even window: pixel centres 0..=255 around 127.5.
        assert_eq!(
            Roi::centred_clamped(127.5, 127.5, 256, 256, 1000, 800),
            Some(Roi::new(0, 0, 256, 256))
        );
        // An even window has no centre pixel: 372.5 rounds away from zero.
        assert_eq!(
            Roi::centred_clamped(500.0, 400.0, 256, 256, 1000, 800),
            Some(Roi::new(373, 273, 256, 256))
        );
        assert_eq!(
            Roi::centred_clamped(500.2, 400.7, 255, 255, 1000, 800),
            Some(Roi::new(373, 274, 255, 255))
        );
        assert_eq!(
            Roi::centred_clamped(-40.0, 790.0, 256, 256, 1000, 800),
            Some(Roi::new(0, 544, 256, 256))
        );
        assert_eq!(
            Roi::centred_clamped(5.0, 5.0, 9, 9, 9, 9),
            Some(Roi::new(0, 0, 9, 9))
        );
        assert_eq!(Roi::centred_clamped(5.0, 5.0, 10, 9, 9, 9), None);
    }
}
