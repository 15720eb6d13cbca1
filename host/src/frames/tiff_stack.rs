//! Multi-page TIFF stacks as ImageJ, Micro-Manager and `zfocus sim` write them.
//!
//! Every IFD (page) is a frame, strip- or tile-organised, uncompressed or with any
//! compression the `tiff` crate decodes. ImageJ's hyperstack description is read only
//! for the frame interval (`finterval=`) and for its "contiguous" layout (a stack
//! over 4 GiB written with a single IFD and `images=N`, the pages following each other
//! uncompressed). Micro-Manager's per-page JSON (tag 51123) gives the capture time
//! (`ElapsedTime-ms`). Colour pages are converted to gray with a note on the frame.
//! This file only reads; [`super::write`] writes.

use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

use tiff::decoder::{Decoder, DecodingResult};
use tiff::tags::Tag;
use tiff::{ColorType, TiffError};

use super::{check_size, luma, Frame, FrameError, FrameNote, FrameSource, Pixels, Sidecar};

/// Micro-Manager's per-image JSON metadata tag.
const MICRO_MANAGER_TAG: u16 = 51123;

/// Frame interval assumed when a file records no capture times, seconds.
pub const DEFAULT_FRAME_INTERVAL_S: f64 = 1.0;

/// What ImageJ's ImageDescription says, where it is an ImageJ one.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
struct ImageJInfo {
    /// `images=N`.
    images: Option<usize>,
    /// `finterval=S`, seconds.
    finterval_s: Option<f64>,
}

fn parse_imagej(description: &str) -> Option<ImageJInfo> {
    if !description.starts_with("ImageJ=") {
        return None;
    }
    let mut info = ImageJInfo::default();
    for line in description.lines() {
        let Some((key, value)) = line.split_once('=') else {
            continue;
        };
        match key.trim() {
            "images" => info.images = value.trim().parse().ok(),
            "finterval" => {
                info.finterval_s = value
                    .trim()
                    .parse()
                    .ok()
                    .filter(|s: &f64| s.is_finite() && *s > 0.0)
            }
            _ => {}
        }
    }
    Some(info)
}

/// The pages of a single-IFD ImageJ stack, one after the other from `offset`.
#[derive(Debug, Clone, Copy)]
struct Contiguous {
    offset: u64,
    pages: usize,
    bytes_per_sample: usize,
    big_endian: bool,
}

/// A multi-page TIFF file read frame by frame.
pub struct TiffStack {
    path: PathBuf,
    decoder: Decoder<BufReader<File>>,
    /// Pages in the file.
    pages: usize,
    /// Next page to read.
    next_page: usize,
    /// Index of this file's first page in the source (non-zero inside a folder).
    first_index: usize,
    /// Size every page must have: the first page's, or the folder's first frame's.
    size: Option<(u32, u32)>,
    /// Interval between frames when the file records no per-frame time.
    interval_s: f64,
    /// Whether `interval_s` came from the file (ImageJ `finterval`) rather than a guess.
    interval_known: bool,
    contiguous: Option<Contiguous>,
    /// Rows by frame index: capture times and ground truth.
    sidecar: Option<Sidecar>,
    /// Where each page read so far keeps its first strip, with the page: no two pages
    /// of a real stack share pixel data, and a crafted file whose thousands of pages
    /// all point at one strip is refused at its second page instead of being decoded
    /// (and measured) for minutes.
    strips: std::collections::HashMap<u64, usize>,
}

impl TiffStack {
    /// Opens `path` and counts its pages.
    pub fn open(path: impl AsRef<Path>) -> Result<TiffStack, FrameError> {
        TiffStack::open_in_sequence(path.as_ref(), 0, None, DEFAULT_FRAME_INTERVAL_S)
    }

    /// Sets the interval between frames, seconds, used when the file records no
    /// capture times (neither Micro-Manager per-page times nor ImageJ's `finterval`).
    /// Ignored unless finite and above zero.
    pub fn with_frame_interval_s(mut self, interval_s: f64) -> TiffStack {
        if !self.interval_known && interval_s.is_finite() && interval_s > 0.0 {
            self.interval_s = interval_s;
        }
        self
    }

    /// Takes each frame's capture time (`time_s`) and ground truth from `sidecar`'s row
    /// with that `frame` index, where there is one (see [`Sidecar::beside`]).
    pub fn with_sidecar(mut self, sidecar: Sidecar) -> TiffStack {
        self.sidecar = Some(sidecar);
        self
    }

    /// Number of frames (pages) in the file.
    pub fn len(&self) -> usize {
        self.pages
    }

    /// Whether the file holds no frame (never true for a file that opened).
    pub fn is_empty(&self) -> bool {
        self.pages == 0
    }

    /// The file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Opens `path` as part of a longer sequence: its first page is frame
    /// `first_index`, and every page must be `size` (when given).
    pub(crate) fn open_in_sequence(
        path: &Path,
        first_index: usize,
        size: Option<(u32, u32)>,
        interval_s: f64,
    ) -> Result<TiffStack, FrameError> {
        let undecodable = |frame: Option<usize>, e: TiffError| decode_error(path, frame, e);
        // A fifo or a device would block the read for ever.
        crate::infile::regular_file(path)?;
        let file = File::open(path).map_err(|source| FrameError::Unreadable {
            path: path.to_owned(),
            source,
        })?;
        let mut decoder = Decoder::new(BufReader::new(file)).map_err(|e| undecodable(None, e))?;
        let imagej = decoder
            .get_tag_ascii_string(Tag::ImageDescription)
            .ok()
            .and_then(|d| parse_imagej(&d));

        // Walk the IFD chain once with a second decoder: a broken page is then reported
        // at open, with its number, and `len` is exact.
        let mut pages = 1;
        {
            let file = File::open(path).map_err(|source| FrameError::Unreadable {
                path: path.to_owned(),
                source,
            })?;
            let mut counter =
                Decoder::new(BufReader::new(file)).map_err(|e| undecodable(None, e))?;
            while counter.more_images() {
                counter
                    .next_image()
                    .map_err(|e| undecodable(Some(first_index + pages), e))?;
                pages += 1;
            }
        }

        let mut contiguous = None;
        if let Some(ImageJInfo {
            images: Some(images),
            ..
        }) = imagej
        {
            if pages == 1 && images > 1 {
                contiguous = Some(contiguous_layout(path, &mut decoder, first_index, images)?);
                pages = images;
            }
        }
        let (interval_s, interval_known) = match imagej.and_then(|i| i.finterval_s) {
            Some(s) => (s, true),
            None => (interval_s, false),
        };
        Ok(TiffStack {
            path: path.to_owned(),
            decoder,
            pages,
            next_page: 0,
            first_index,
            size,
            interval_s,
            interval_known,
            contiguous,
            sidecar: None,
            strips: std::collections::HashMap::new(),
        })
    }

    /// The size of the pages so far (the first page's once one was read).
    pub(crate) fn size(&self) -> Option<(u32, u32)> {
        self.size
    }

    fn read_page(&mut self) -> Result<Frame, FrameError> {
        let page = self.next_page;
        let index = self.first_index + page;
        if page > 0 && self.contiguous.is_none() {
            self.decoder
                .next_image()
                .map_err(|e| decode_error(&self.path, Some(index), e))?;
        }
        let dims = self
            .decoder
            .dimensions()
            .map_err(|e| decode_error(&self.path, Some(index), e))?;
        match self.size {
            Some(first) => check_size(&self.path, index, first, dims)?,
            None => self.size = Some(dims),
        }
        let mut notes = Vec::new();
        let pixels = match self.contiguous {
            Some(c) => read_contiguous(&self.path, c, page, dims, index)?,
            None => {
                let strip = self
                    .decoder
                    .find_tag_unsigned_vec::<u64>(Tag::StripOffsets)
                    .ok()
                    .flatten()
                    .and_then(|v| v.first().copied());
                if let Some(offset) = strip {
                    if let Some(&earlier) = self.strips.get(&offset) {
                        return Err(FrameError::Undecodable {
                            path: self.path.clone(),
                            frame: Some(index),
                            detail: format!(
                                "its pixel data is page {}'s (the strip at byte {offset}): \
                                 the pages of a stack never share pixels, so the file is \
                                 damaged or crafted",
                                self.first_index + earlier
                            ),
                        });
                    }
                    self.strips.insert(offset, page);
                }
                let color = self
                    .decoder
                    .colortype()
                    .map_err(|e| unsupported_or_undecodable(&self.path, index, None, e))?;
                let data = self
                    .decoder
                    .read_image()
                    .map_err(|e| unsupported_or_undecodable(&self.path, index, Some(color), e))?;
                let (pixels, note) = to_gray(data, color, dims).map_err(|pixel_type| {
                    FrameError::UnsupportedPixels {
                        path: self.path.clone(),
                        frame: index,
                        pixel_type,
                    }
                })?;
                notes.extend(note);
                pixels
            }
        };
        let row = self.sidecar.as_ref().and_then(|s| s.frame(index));
        let recorded = row
            .and_then(|r| r.time_s)
            .or_else(|| self.micro_manager_time_s());
        let timestamp_s = match recorded {
            Some(t) => t,
            None => {
                if !self.interval_known {
                    notes.push(FrameNote::TimestampAssumed);
                }
                index as f64 * self.interval_s
            }
        };
        self.next_page += 1;
        Ok(Frame {
            index,
            timestamp_s,
            width_px: dims.0,
            height_px: dims.1,
            bit_depth: pixels.container_bits(),
            pixels,
            truth: row.and_then(|r| r.truth),
            notes,
        })
    }

    /// `ElapsedTime-ms` from the page's Micro-Manager metadata, in seconds.
    fn micro_manager_time_s(&mut self) -> Option<f64> {
        if self.contiguous.is_some() {
            return None;
        }
        let json = self
            .decoder
            .get_tag_ascii_string(Tag::Unknown(MICRO_MANAGER_TAG))
            .ok()?;
        let value: serde_json::Value = serde_json::from_str(json.trim_end_matches('\0')).ok()?;
        let ms = value.get("ElapsedTime-ms")?;
        // Micro-Manager 1.4 writes a number, 2.0 sometimes a string.
        let ms = ms
            .as_f64()
            .or_else(|| ms.as_str().and_then(|s| s.trim().parse().ok()))?;
        (ms.is_finite()).then_some(ms / 1000.0)
    }
}

impl std::fmt::Debug for TiffStack {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TiffStack")
            .field("path", &self.path)
            .field("pages", &self.pages)
            .field("next_page", &self.next_page)
            .field("size", &self.size)
            .field("contiguous", &self.contiguous.is_some())
            .finish()
    }
}

impl FrameSource for TiffStack {
    fn next_frame(&mut self) -> Result<Option<Frame>, FrameError> {
        if self.next_page >= self.pages {
            return Ok(None);
        }
        self.read_page().map(Some)
    }

    fn remaining(&self) -> Option<usize> {
        Some(self.pages - self.next_page)
    }

    fn describe(&self) -> String {
        self.path.display().to_string()
    }
}

fn decode_error(path: &Path, frame: Option<usize>, e: TiffError) -> FrameError {
    match e {
        TiffError::IoError(source) if frame.is_none() => FrameError::Unreadable {
            path: path.to_owned(),
            source,
        },
        other => FrameError::Undecodable {
            path: path.to_owned(),
            frame,
            detail: other.to_string(),
        },
    }
}

fn unsupported_or_undecodable(
    path: &Path,
    frame: usize,
    color: Option<ColorType>,
    e: TiffError,
) -> FrameError {
    match e {
        TiffError::UnsupportedError(u) => FrameError::UnsupportedPixels {
            path: path.to_owned(),
            frame,
            pixel_type: match color {
                Some(c) => format!("{} ({u})", color_name(c)),
                None => u.to_string(),
            },
        },
        other => decode_error(path, Some(frame), other),
    }
}

fn color_name(c: ColorType) -> String {
    match c {
        ColorType::Gray(b) => format!("{b}-bit gray"),
        ColorType::GrayA(b) => format!("{b}-bit gray + alpha"),
        ColorType::RGB(b) => format!("RGB {b}-bit"),
        ColorType::RGBA(b) => format!("RGBA {b}-bit"),
        ColorType::Palette(b) => format!("{b}-bit palette (indexed colour)"),
        ColorType::CMYK(b) => format!("CMYK {b}-bit"),
        ColorType::CMYKA(b) => format!("CMYKA {b}-bit"),
        ColorType::YCbCr(b) => format!("YCbCr {b}-bit"),
        ColorType::Lab(b) => format!("CIE L*a*b* {b}-bit"),
        ColorType::Multiband {
            bit_depth,
            num_samples,
        } => format!("{num_samples} samples of {bit_depth} bits"),
        other => format!("{other:?}"),
    }
}

fn result_name(r: &DecodingResult) -> &'static str {
    match r {
        DecodingResult::U8(_) => "8-bit unsigned",
        DecodingResult::U16(_) => "16-bit unsigned",
        DecodingResult::U32(_) => "32-bit unsigned integer",
        DecodingResult::U64(_) => "64-bit unsigned integer",
        DecodingResult::F16(_) => "16-bit float",
        DecodingResult::F32(_) => "32-bit float",
        DecodingResult::F64(_) => "64-bit float",
        DecodingResult::I8(_) => "8-bit signed integer",
        DecodingResult::I16(_) => "16-bit signed integer",
        DecodingResult::I32(_) => "32-bit signed integer",
        DecodingResult::I64(_) => "64-bit signed integer",
    }
}

/// Gray pixels from a decoded page, converting colour; the error names the pixel type.
fn to_gray(
    data: DecodingResult,
    color: ColorType,
    (w, h): (u32, u32),
) -> Result<(Pixels, Option<FrameNote>), String> {
    let n = w as usize * h as usize;
    let unsupported =
        |data: &DecodingResult| format!("{} ({})", color_name(color), result_name(data));
    // Samples per pixel and whether the first three are R, G, B.
    let (samples, rgb) = match color {
        ColorType::Gray(8 | 16) => (1, false),
        ColorType::GrayA(8 | 16) => (2, false),
        ColorType::Multiband {
            bit_depth: 8 | 16,
            num_samples,
        } => (usize::from(num_samples), false),
        ColorType::RGB(8 | 16) => (3, true),
        ColorType::RGBA(8 | 16) => (4, true),
        _ => return Err(unsupported(&data)),
    };
    let note = (samples > 1).then(|| FrameNote::ConvertedToGray {
        from: color_name(color),
    });
    match data {
        DecodingResult::U8(v) if v.len() == n * samples => {
            let gray = if samples == 1 {
                v
            } else {
                v.chunks_exact(samples)
                    .map(|p| gray_of(p.iter().map(|&s| u32::from(s)), rgb) as u8)
                    .collect()
            };
            Ok((Pixels::Gray8(gray), note))
        }
        DecodingResult::U16(v) if v.len() == n * samples => {
            let gray = if samples == 1 {
                v
            } else {
                v.chunks_exact(samples)
                    .map(|p| gray_of(p.iter().map(|&s| u32::from(s)), rgb) as u16)
                    .collect()
            };
            Ok((Pixels::Gray16(gray), note))
        }
        other => Err(unsupported(&other)),
    }
}

fn gray_of(mut samples: impl Iterator<Item = u32>, rgb: bool) -> u32 {
    let first = samples.next().unwrap_or(0);
    if rgb {
        let g = samples.next().unwrap_or(first);
        let b = samples.next().unwrap_or(first);
        luma(first, g, b)
    } else {
        // Gray plus alpha or extra samples: the first sample is the gray value.
        first
    }
}

/// Checks that a single-IFD ImageJ stack really is contiguous raw gray, and where.
fn contiguous_layout(
    path: &Path,
    decoder: &mut Decoder<BufReader<File>>,
    frame: usize,
    images: usize,
) -> Result<Contiguous, FrameError> {
    let bad = |what: String| FrameError::Undecodable {
        path: path.to_owned(),
        frame: Some(frame),
        detail: format!("ImageJ says images={images} in one IFD, but {what}"),
    };
    let compression = decoder
        .find_tag_unsigned::<u16>(Tag::Compression)
        .ok()
        .flatten()
        .unwrap_or(1);
    if compression != 1 {
        return Err(bad(format!(
            "the pages are compressed (TIFF compression {compression})"
        )));
    }
    let color = decoder
        .colortype()
        .map_err(|e| decode_error(path, Some(frame), e))?;
    let bytes_per_sample = match color {
        ColorType::Gray(8) => 1,
        ColorType::Gray(16) => 2,
        other => {
            return Err(FrameError::UnsupportedPixels {
                path: path.to_owned(),
                frame,
                pixel_type: format!("{} in a contiguous ImageJ stack", color_name(other)),
            })
        }
    };
    let offset = decoder
        .find_tag_unsigned_vec::<u64>(Tag::StripOffsets)
        .ok()
        .flatten()
        .and_then(|v| v.first().copied())
        .ok_or_else(|| bad("it has no strip offsets".to_owned()))?;
    let big_endian = matches!(decoder.byte_order(), tiff::tags::ByteOrder::BigEndian);
    Ok(Contiguous {
        offset,
        pages: images,
        bytes_per_sample,
        big_endian,
    })
}

fn read_contiguous(
    path: &Path,
    c: Contiguous,
    page: usize,
    (w, h): (u32, u32),
    index: usize,
) -> Result<Pixels, FrameError> {
    let page_bytes = w as usize * h as usize * c.bytes_per_sample;
    let unreadable = |e: std::io::Error| FrameError::Undecodable {
        path: path.to_owned(),
        frame: Some(index),
        detail: format!(
            "page {} of {} of the contiguous ImageJ stack cannot be read: {e}",
            page + 1,
            c.pages
        ),
    };
    let mut file = File::open(path).map_err(|source| FrameError::Unreadable {
        path: path.to_owned(),
        source,
    })?;
    file.seek(SeekFrom::Start(c.offset + (page * page_bytes) as u64))
        .map_err(unreadable)?;
    let mut raw = vec![0u8; page_bytes];
    file.read_exact(&mut raw).map_err(unreadable)?;
    Ok(if c.bytes_per_sample == 1 {
        Pixels::Gray8(raw)
    } else {
        Pixels::Gray16(
            raw.chunks_exact(2)
                .map(|b| {
                    if c.big_endian {
                        u16::from_be_bytes([b[0], b[1]])
                    } else {
                        u16::from_le_bytes([b[0], b[1]])
                    }
                })
                .collect(),
        )
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn imagej_descriptions_are_parsed() {
        let d = "ImageJ=1.54f\nimages=600\nframes=600\nfinterval=0.02\nloop=false\n";
        assert_eq!(
            parse_imagej(d),
            Some(ImageJInfo {
                images: Some(600),
                finterval_s: Some(0.02)
            })
        );
        assert_eq!(parse_imagej("Micro-Manager"), None);
        let d = "ImageJ=1.54f\nfinterval=-1\n";
        assert_eq!(parse_imagej(d).and_then(|i| i.finterval_s), None);
    }

    #[test]
    fn colour_is_converted_with_a_note() {
        let data = DecodingResult::U8(vec![255, 0, 0, 10, 10, 10]);
        let (p, note) = to_gray(data, ColorType::RGB(8), (2, 1)).unwrap();
        assert_eq!(p, Pixels::Gray8(vec![76, 10]));
        assert_eq!(
            note,
            Some(FrameNote::ConvertedToGray {
                from: "RGB 8-bit".into()
            })
        );
        let data = DecodingResult::U16(vec![1000, 65535]);
        let (p, note) = to_gray(data, ColorType::GrayA(16), (1, 1)).unwrap();
        assert_eq!(p, Pixels::Gray16(vec![1000]));
        assert!(note.is_some());
    }

    #[test]
    fn float_and_signed_pages_are_refused_by_name() {
        let e = to_gray(DecodingResult::F32(vec![0.5]), ColorType::Gray(32), (1, 1)).unwrap_err();
        assert_eq!(e, "32-bit gray (32-bit float)");
        let e = to_gray(DecodingResult::I16(vec![-1]), ColorType::Gray(16), (1, 1)).unwrap_err();
        assert_eq!(e, "16-bit gray (16-bit signed integer)");
        let e = to_gray(DecodingResult::U8(vec![1]), ColorType::Palette(8), (1, 1)).unwrap_err();
        assert_eq!(e, "8-bit palette (indexed colour) (8-bit unsigned)");
    }
}
