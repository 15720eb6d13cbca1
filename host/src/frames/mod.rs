//! Frames and where they come from: the [`FrameSource`] trait, the [`Frame`] it
//! yields, and its implementations ([`TiffStack`], [`ImageFolder`] and, with the
//! `sim` feature, the simulated camera in `crate::sim::camera`); ground truth from CSV
//! sidecars ([`sidecar`]); the writers that put
//! frames back on disk ([`write`]) and the contact sheets that show them
//! ([`contact_sheet`]).
//!
//! This module owns pixels and files. It must not estimate depth or talk to a
//! controller: a frame carries the ground truth it was made with, nothing more.

use std::path::{Path, PathBuf};

pub mod contact_sheet;
pub mod folder;
pub mod sidecar;
pub mod tiff_stack;
pub mod write;

pub use contact_sheet::{ContactSheet, SheetError, SheetTile};
pub use folder::{natural_cmp, ImageFolder};
pub use sidecar::{Sidecar, SidecarRow};
pub use tiff_stack::TiffStack;
pub use write::{CsvWriter, PngWriter, TiffStackWriter, WriteError};

/// Gray pixel values, row-major, top row first.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Pixels {
    /// One byte per pixel.
    Gray8(Vec<u8>),
    /// Two bytes per pixel (12-bit cameras fill the low 12 bits).
    Gray16(Vec<u16>),
}

impl Pixels {
    /// Number of pixels.
    pub fn len(&self) -> usize {
        match self {
            Pixels::Gray8(v) => v.len(),
            Pixels::Gray16(v) => v.len(),
        }
    }

    /// Whether there are no pixels.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Bits of the container: 8 or 16.
    pub fn container_bits(&self) -> u8 {
        match self {
            Pixels::Gray8(_) => 8,
            Pixels::Gray16(_) => 16,
        }
    }

    /// The pixel at `i` as a `u16`, whatever the container.
    pub fn get(&self, i: usize) -> Option<u16> {
        match self {
            Pixels::Gray8(v) => v.get(i).map(|&p| u16::from(p)),
            Pixels::Gray16(v) => v.get(i).copied(),
        }
    }
}

/// Ground truth a frame was made with, where it is known (simulated frames, or a
/// recorded stack with a sidecar CSV). Lengths in micrometres, angles in degrees.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GroundTruth {
    /// `z_object - z_focal_plane`, um; positive: the object is beyond the focal plane.
    pub defocus_um: f64,
    /// True position at exposure of the axis that carries the object, um, where known:
    /// the piezo for objects on the sample stage, the manipulator for a held tool.
    pub stage_z_um: Option<f64>,
    /// True position of the manipulator at exposure, um, where known (the simulated
    /// cameras); with the piezo on the manipulator's z it is part of `stage_z_um`.
    pub manipulator_um: Option<f64>,
    /// The object's pose, for scenes whose object has one (the mobile microrobots).
    pub pose: Option<Pose>,
}

/// Out-of-plane and planar orientation of a mobile object, degrees.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Pose {
    /// Rotation about the x axis (out of plane), degrees.
    pub pitch_deg: f64,
    /// Rotation about the y axis (out of plane), degrees.
    pub roll_deg: f64,
    /// Rotation about the optical (z) axis, in the image plane, degrees.
    pub yaw_deg: f64,
}

/// Something a source did to a frame that a careful user should know about.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum FrameNote {
    /// A colour frame was converted to gray (ITU-R BT.601 luma, alpha dropped).
    ConvertedToGray {
        /// What it was, e.g. "RGB 8-bit".
        from: String,
    },
    /// The file holds no capture time: the timestamp is `index * interval`.
    TimestampAssumed,
}

/// One gray camera frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// Position in its source, from 0.
    pub index: usize,
    /// Capture (exposure) time, seconds from the start of the source.
    pub timestamp_s: f64,
    /// Width, pixels.
    pub width_px: u32,
    /// Height, pixels.
    pub height_px: u32,
    /// Significant bits per pixel: 8, 12 or 16 (at most the container's).
    pub bit_depth: u8,
    /// The pixels, `width_px * height_px` of them.
    pub pixels: Pixels,
    /// Ground truth, where known.
    pub truth: Option<GroundTruth>,
    /// What the source did to the frame on the way (empty for most frames).
    pub notes: Vec<FrameNote>,
}

impl Frame {
    /// Largest value a pixel can take at this frame's bit depth.
    pub fn max_value(&self) -> u16 {
        // `bit_depth` is 1..=16 by construction; clamp rather than overflow.
        let bits = u32::from(self.bit_depth.clamp(1, 16));
        ((1u32 << bits) - 1) as u16
    }

    /// The pixel at column `x`, row `y`, as a `u16`.
    pub fn pixel(&self, x: u32, y: u32) -> Option<u16> {
        if x >= self.width_px || y >= self.height_px {
            return None;
        }
        self.pixels
            .get(y as usize * self.width_px as usize + x as usize)
    }

    /// The `width_px` x `height_px` region whose top-left pixel is (`x`, `y`), as a
    /// frame with the same index, time, bit depth and truth; `None` unless it lies
    /// wholly inside this frame and is not empty.
    pub fn crop(&self, x: u32, y: u32, width_px: u32, height_px: u32) -> Option<Frame> {
        let fits = |o: u32, n: u32, len: u32| n > 0 && o.checked_add(n).is_some_and(|e| e <= len);
        if !fits(x, width_px, self.width_px) || !fits(y, height_px, self.height_px) {
            return None;
        }
        let w = self.width_px as usize;
        let rows = (y as usize..(y + height_px) as usize)
            .map(|r| r * w + x as usize..r * w + (x + width_px) as usize);
        let pixels = match &self.pixels {
            Pixels::Gray8(v) => Pixels::Gray8(rows.flat_map(|r| v[r].iter().copied()).collect()),
            Pixels::Gray16(v) => Pixels::Gray16(rows.flat_map(|r| v[r].iter().copied()).collect()),
        };
        Some(Frame {
            width_px,
            height_px,
            pixels,
            ..self.clone()
        })
    }

    /// The pixels as `f32` in [0, 1] (divided by [`Frame::max_value`]).
    pub fn to_unit_f32(&self) -> Vec<f32> {
        let scale = 1.0 / f32::from(self.max_value());
        match &self.pixels {
            Pixels::Gray8(v) => v.iter().map(|&p| f32::from(p) * scale).collect(),
            Pixels::Gray16(v) => v.iter().map(|&p| f32::from(p) * scale).collect(),
        }
    }
}

/// A sequence of frames: a file, a folder, a camera.
pub trait FrameSource {
    /// The next frame, or `None` after the last.
    fn next_frame(&mut self) -> Result<Option<Frame>, FrameError>;

    /// How many frames are left, where the source knows.
    fn remaining(&self) -> Option<usize>;

    /// A name for messages: the file or folder, or the camera's scene.
    fn describe(&self) -> String;

    /// Reads every remaining frame, refusing ([`FrameError::OverBudget`]) a source whose
    /// frames would hold more than [`crate::infile::MEMORY_BUDGET_BYTES`]: after the first
    /// frame when the source knows its length, else as soon as the frames read exceed it.
    fn read_all(&mut self) -> Result<Vec<Frame>, FrameError> {
        let budget = crate::infile::MEMORY_BUDGET_BYTES;
        // A file's claimed length is not trusted with an allocation.
        let mut frames = Vec::with_capacity(self.remaining().unwrap_or(0).min(1024));
        let mut held: u64 = 0;
        while let Some(f) = self.next_frame()? {
            let bytes = frame_bytes(&f);
            let left = self.remaining().unwrap_or(0) as u64;
            held = held.saturating_add(bytes);
            let needed = held.saturating_add(bytes.saturating_mul(left));
            if needed > budget {
                return Err(FrameError::OverBudget {
                    what: self.describe(),
                    frames: frames.len() + 1 + left as usize,
                    bytes: needed,
                    budget,
                });
            }
            frames.push(f);
        }
        Ok(frames)
    }
}

/// Bytes a frame's pixels hold.
pub fn frame_bytes(f: &Frame) -> u64 {
    f.pixels.len() as u64 * u64::from(f.pixels.container_bits() / 8)
}

/// Opens a FILE of frames as the README promises them: a folder of images
/// ([`ImageFolder`]), a single PNG, or a TIFF (one page or a stack, [`TiffStack`]),
/// told apart by the file's first bytes. Anything but a regular file or a folder (a
/// fifo, a device) is refused before it is opened, so nothing blocks.
pub fn open(path: &Path) -> Result<Box<dyn FrameSource>, FrameError> {
    if crate::infile::file_or_folder(path)? {
        return Ok(Box::new(ImageFolder::open(path)?));
    }
    let mut magic = [0u8; 8];
    let n = {
        use std::io::Read as _;
        let mut f = std::fs::File::open(path).map_err(|source| FrameError::Unreadable {
            path: path.to_owned(),
            source,
        })?;
        let mut n = 0;
        while n < magic.len() {
            match f.read(&mut magic[n..]) {
                Ok(0) => break,
                Ok(k) => n += k,
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(source) => {
                    return Err(FrameError::Unreadable {
                        path: path.to_owned(),
                        source,
                    })
                }
            }
        }
        n
    };
    let head = &magic[..n];
    if head.starts_with(b"\x89PNG\r\n\x1a\n") {
        return Ok(Box::new(ImageFolder::from_files(vec![path.to_owned()])?));
    }
    let tiff = [b"II*\0", b"MM\0*", b"II+\0", b"MM\0+"];
    if tiff.iter().any(|m| head.starts_with(*m)) {
        return Ok(Box::new(TiffStack::open(path)?));
    }
    Err(FrameError::Undecodable {
        path: path.to_owned(),
        frame: None,
        detail: "neither a TIFF nor a PNG image (by its first bytes); zfocus reads TIFF \
                 stacks, single PNG or TIFF images, and folders of them"
            .into(),
    })
}

/// Why a frame could not be had. Every variant names the file and, where there is
/// one, the frame.
#[derive(Debug, thiserror::Error)]
pub enum FrameError {
    /// The file or folder cannot be opened or read.
    #[error("cannot read {}: {source}", path.display())]
    Unreadable {
        /// The file or folder.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// The file is not a TIFF / PNG that can be decoded.
    #[error("cannot decode {}{}: {detail}", path.display(), frame_suffix(*frame))]
    Undecodable {
        /// The file.
        path: PathBuf,
        /// The frame (page) within the file, where the file opened at all.
        frame: Option<usize>,
        /// What the decoder said.
        detail: String,
    },
    /// A pixel type zfocus does not read (float, signed, packed 12-bit, palette, ...).
    #[error(
        "{}, frame {frame}: unsupported pixel type {pixel_type}: zfocus reads 8- or 16-bit \
         unsigned gray (colour is converted to gray); convert the file, e.g. in ImageJ with \
         Image > Type > 16-bit",
        path.display()
    )]
    UnsupportedPixels {
        /// The file.
        path: PathBuf,
        /// The frame.
        frame: usize,
        /// What the file holds, e.g. "32-bit float gray".
        pixel_type: String,
    },
    /// A frame whose size differs from the first frame's.
    #[error(
        "{}, frame {frame}: {got_width}x{got_height} px, but frame 0 is \
         {width}x{height} px; all frames of one stack must have one size",
        path.display()
    )]
    SizeMismatch {
        /// The file holding the odd frame.
        path: PathBuf,
        /// The odd frame's index in the source.
        frame: usize,
        /// The first frame's width, px.
        width: u32,
        /// The first frame's height, px.
        height: u32,
        /// The odd frame's width, px.
        got_width: u32,
        /// The odd frame's height, px.
        got_height: u32,
    },
    /// The path is not a file or folder that can be read safely (a fifo, a device).
    #[error(transparent)]
    Input(#[from] crate::infile::InputError),
    /// The frames would take more memory than zfocus allows itself.
    #[error(
        "{what}: {frames} frames of this size need {} MiB, more than the {} MiB zfocus \
         holds at once (zfocus::infile::MEMORY_BUDGET_BYTES): split the stack or crop it",
        bytes.div_ceil(1 << 20),
        budget >> 20
    )]
    OverBudget {
        /// The source (file or folder).
        what: String,
        /// Frames it holds.
        frames: usize,
        /// Bytes they would need.
        bytes: u64,
        /// The budget, bytes.
        budget: u64,
    },
    /// A folder with no PNG or TIFF in it.
    #[error("{} holds no .png, .tif or .tiff images", path.display())]
    EmptyFolder {
        /// The folder.
        path: PathBuf,
    },
    /// A sidecar CSV that cannot be used.
    #[error("{}, line {line}: {detail}", path.display())]
    Sidecar {
        /// The CSV.
        path: PathBuf,
        /// The line, from 1.
        line: usize,
        /// What is wrong.
        detail: String,
    },
    /// The simulated camera could not render a frame.
    #[error("the simulated camera cannot render frame {frame}: {detail}")]
    Render {
        /// The frame.
        frame: usize,
        /// Why.
        detail: String,
    },
    /// The truth about the stage (the simulated rig) is not available.
    #[error("cannot read the stage position for frame {frame}: {detail}")]
    StageTruth {
        /// The frame.
        frame: usize,
        /// Why.
        detail: String,
    },
}

fn frame_suffix(frame: Option<usize>) -> String {
    frame.map(|f| format!(", frame {f}")).unwrap_or_default()
}

/// Checks that a frame of `got` size matches the first frame's `first` size.
pub(crate) fn check_size(
    path: &Path,
    frame: usize,
    first: (u32, u32),
    got: (u32, u32),
) -> Result<(), FrameError> {
    if first == got {
        Ok(())
    } else {
        Err(FrameError::SizeMismatch {
            path: path.to_owned(),
            frame,
            width: first.0,
            height: first.1,
            got_width: got.0,
            got_height: got.1,
        })
    }
}

/// BT.601 luma of an RGB triple, rounded.
pub(crate) fn luma(r: u32, g: u32, b: u32) -> u32 {
    // Integer weights summing to 1000: exact and deterministic.
    (299 * r + 587 * g + 114 * b + 500) / 1000
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(bits: u8, pixels: Pixels) -> Frame {
        Frame {
            index: 0,
            timestamp_s: 0.0,
            width_px: 2,
            height_px: 1,
            bit_depth: bits,
            pixels,
            truth: None,
            notes: Vec::new(),
        }
    }

    #[test]
    fn max_value_follows_the_bit_depth() {
        assert_eq!(frame(8, Pixels::Gray8(vec![0, 255])).max_value(), 255);
        assert_eq!(frame(12, Pixels::Gray16(vec![0, 4095])).max_value(), 4095);
        assert_eq!(frame(16, Pixels::Gray16(vec![0, 1])).max_value(), 65535);
    }

    #[test]
    fn unit_scaling_and_pixel_access() {
        let f = frame(12, Pixels::Gray16(vec![0, 4095]));
        assert_eq!(f.to_unit_f32(), vec![0.0, 1.0]);
        assert_eq!(f.pixel(1, 0), Some(4095));
        assert_eq!(f.pixel(2, 0), None);
        assert_eq!(f.pixel(0, 1), None);
    }

    #[test]
    fn crops_stay_inside_the_frame() {
        let f = Frame {
            width_px: 3,
            height_px: 2,
            pixels: Pixels::Gray8(vec![0, 1, 2, 3, 4, 5]),
            ..frame(8, Pixels::Gray8(vec![]))
        };
        let c = f.crop(1, 0, 2, 2).unwrap();
        assert_eq!((c.width_px, c.height_px), (2, 2));
        assert_eq!(c.pixels, Pixels::Gray8(vec![1, 2, 4, 5]));
        assert!(f.crop(2, 0, 2, 1).is_none());
        assert!(f.crop(0, 0, 0, 1).is_none());
        assert!(f.crop(u32::MAX, 0, 2, 1).is_none());
    }

    #[test]
    fn luma_of_gray_is_gray() {
        for v in [0, 1, 128, 255, 65535] {
            assert_eq!(luma(v, v, v), v);
        }
    }

    #[test]
    fn size_mismatch_names_frame_and_sizes() {
        let e = check_size(Path::new("a.tif"), 3, (256, 256), (128, 256)).unwrap_err();
        assert_eq!(
            e.to_string(),
            "a.tif, frame 3: 128x256 px, but frame 0 is 256x256 px; all frames of one stack must have one size"
        );
    }
}
