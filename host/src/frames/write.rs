//! Writers: frames to multi-page TIFF stacks and PNG files (8- or 16-bit gray), and
//! CSV sidecars for their ground truth.
//!
//! TIFF stacks are written uncompressed, one strip per page, with an ImageJ
//! description when asked for, so that ImageJ / Fiji open them as a z-stack or a time
//! series with the right spacing. 12-bit frames are stored unscaled in 16-bit pages
//! (as Micro-Manager does) with ImageJ's display range set to 0..4095. Nothing here
//! reads files; see [`super::tiff_stack`] and [`super::folder`].
//!
//! Every file is written under a temporary name beside its final one and renamed into
//! place when complete ([`crate::outfile::AtomicFile`]): a failed or interrupted write
//! leaves the final name as it was. Whether an existing file may be replaced is the
//! caller's decision, checked before it starts ([`crate::outfile::Outputs`]).

use std::fmt::Write as _;
use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, PoisonError};

use tiff::encoder::{colortype, Rational, TiffEncoder};
use tiff::tags::{ResolutionUnit, Tag};

use super::{Frame, Pixels};
use crate::outfile::{AtomicFile, OutputError};

/// Why frames or a sidecar could not be written. Every variant names the file.
#[derive(Debug, thiserror::Error)]
pub enum WriteError {
    /// The file cannot be created or written.
    #[error("cannot write {}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// The encoder refused.
    #[error("cannot encode {}{}: {detail}", path.display(), frame.map(|f| format!(", frame {f}")).unwrap_or_default())]
    Encode {
        /// The file.
        path: PathBuf,
        /// The frame, where one was being written.
        frame: Option<usize>,
        /// What the encoder said.
        detail: String,
    },
    /// A frame that does not fit the stack being written.
    #[error(
        "{}, frame {frame}: {got}, but the stack's first frame is {first}; a stack's frames \
         must share one size and pixel type",
        path.display()
    )]
    Mismatch {
        /// The file.
        path: PathBuf,
        /// The frame's position in the stack.
        frame: usize,
        /// The first frame's size and type, e.g. "256x256 px 8-bit".
        first: String,
        /// The odd frame's.
        got: String,
    },
    /// The output path cannot be used (see [`crate::outfile`]).
    #[error(transparent)]
    Output(#[from] OutputError),
    /// A row with a different number of fields than the header.
    #[error("{}: row {row} has {got} fields, the header {expected}", path.display())]
    CsvRow {
        /// The file.
        path: PathBuf,
        /// The row, from 1 after the header.
        row: usize,
        /// Fields in the header.
        expected: usize,
        /// Fields given.
        got: usize,
    },
}

fn io_error(path: &Path) -> impl Fn(std::io::Error) -> WriteError + '_ {
    move |source| WriteError::Io {
        path: path.to_owned(),
        source,
    }
}

/// What ImageJ should make of a stack.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum StackAxis {
    /// A through-focus z-stack, `spacing_um` between slices.
    Z {
        /// Distance between slices, um.
        spacing_um: f64,
    },
    /// A time series, `interval_s` between frames.
    Time {
        /// Frame interval, seconds.
        interval_s: f64,
    },
}

/// The ImageJ metadata of a stack: its length, its axis, and the pixel size.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImageJMeta {
    /// Number of frames that will be written.
    pub frames: usize,
    /// What the frames are.
    pub axis: StackAxis,
    /// Pixel size at the sample, um, where known.
    pub pixel_um: Option<f64>,
}

impl ImageJMeta {
    /// The ImageDescription text, given the stack's significant bits.
    fn description(&self, bit_depth: u8) -> String {
        let mut d = format!("ImageJ=1.54f\nimages={}\n", self.frames);
        match self.axis {
            StackAxis::Z { spacing_um } => {
                let _ = write!(d, "slices={}\nspacing={spacing_um}\n", self.frames);
            }
            StackAxis::Time { interval_s } => {
                let _ = write!(d, "frames={}\nfinterval={interval_s}\n", self.frames);
            }
        }
        if self.pixel_um.is_some() || matches!(self.axis, StackAxis::Z { .. }) {
            d.push_str("unit=micron\n");
        }
        d.push_str("loop=false\n");
        if bit_depth > 8 {
            let max = (1u32 << bit_depth.min(16)) - 1;
            let _ = write!(d, "min=0.0\nmax={max}.0\n");
        }
        d
    }
}

/// The stack's file, shared between the TIFF encoder (which owns its writer and has
/// no way to give it back) and [`TiffStackWriter::finish`], which must flush it to
/// report a failed write instead of losing it in a drop.
#[derive(Clone)]
struct SharedFile(Arc<Mutex<BufWriter<AtomicFile>>>);

impl SharedFile {
    fn lock(&self) -> std::sync::MutexGuard<'_, BufWriter<AtomicFile>> {
        // Only this thread ever holds the lock; a poisoned one still has a valid file.
        self.0.lock().unwrap_or_else(PoisonError::into_inner)
    }
}

impl Write for SharedFile {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.lock().write(buf)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.lock().flush()
    }
}

impl Seek for SharedFile {
    fn seek(&mut self, pos: SeekFrom) -> std::io::Result<u64> {
        self.lock().seek(pos)
    }
}

/// A multi-page TIFF being written, one frame at a time.
pub struct TiffStackWriter {
    path: PathBuf,
    file: SharedFile,
    encoder: TiffEncoder<SharedFile>,
    imagej: Option<ImageJMeta>,
    /// Size, container bits and significant bits of the first frame.
    first: Option<(u32, u32, u8, u8)>,
    written: usize,
}

impl TiffStackWriter {
    /// Starts writing `path` (under a temporary name until [`finish`](Self::finish)).
    /// With `imagej`, the first page carries ImageJ's description (and every page the
    /// pixel size, where given).
    pub fn create(
        path: impl AsRef<Path>,
        imagej: Option<ImageJMeta>,
    ) -> Result<TiffStackWriter, WriteError> {
        let path = path.as_ref();
        let file = AtomicFile::create(path)?;
        let file = SharedFile(Arc::new(Mutex::new(BufWriter::new(file))));
        let encoder = TiffEncoder::new(file.clone()).map_err(|e| WriteError::Encode {
            path: path.to_owned(),
            frame: None,
            detail: e.to_string(),
        })?;
        Ok(TiffStackWriter {
            path: path.to_owned(),
            file,
            encoder,
            imagej,
            first: None,
            written: 0,
        })
    }

    /// Appends `frame` as the next page. Every frame must have the first one's size
    /// and container (8 or 16 bits).
    pub fn write(&mut self, frame: &Frame) -> Result<(), WriteError> {
        let bits = frame.pixels.container_bits();
        let shape = (frame.width_px, frame.height_px, bits, frame.bit_depth);
        let describe = |(w, h, b, _): (u32, u32, u8, u8)| format!("{w}x{h} px {b}-bit");
        match self.first {
            Some(first) if (first.0, first.1, first.2) != (shape.0, shape.1, shape.2) => {
                return Err(WriteError::Mismatch {
                    path: self.path.clone(),
                    frame: self.written,
                    first: describe(first),
                    got: describe(shape),
                })
            }
            Some(_) => {}
            None => self.first = Some(shape),
        }
        if frame.pixels.len() != frame.width_px as usize * frame.height_px as usize {
            return Err(self.encode_error(format!(
                "{} pixels for {}x{} px",
                frame.pixels.len(),
                frame.width_px,
                frame.height_px
            )));
        }
        let page = Page {
            width_px: frame.width_px,
            height_px: frame.height_px,
            description: if self.written == 0 {
                self.imagej.map(|m| m.description(frame.bit_depth))
            } else {
                None
            },
            pixel_um: self.imagej.and_then(|m| m.pixel_um),
        };
        let result = match &frame.pixels {
            Pixels::Gray8(data) => write_page::<colortype::Gray8>(&mut self.encoder, &page, data),
            Pixels::Gray16(data) => write_page::<colortype::Gray16>(&mut self.encoder, &page, data),
        };
        result.map_err(|e| self.encode_error(e.to_string()))?;
        self.written += 1;
        Ok(())
    }

    /// Flushes the file and renames it to its final name; returns the number of pages
    /// written.
    pub fn finish(self) -> Result<usize, WriteError> {
        let TiffStackWriter {
            path,
            file,
            encoder,
            written,
            ..
        } = self;
        // The encoder holds the other handle on the file.
        drop(encoder);
        let shared = Arc::try_unwrap(file.0).map_err(|_| WriteError::Encode {
            path: path.clone(),
            frame: None,
            detail: "the TIFF encoder still holds the file".into(),
        })?;
        let out = shared
            .into_inner()
            .unwrap_or_else(PoisonError::into_inner)
            .into_inner()
            .map_err(|e| WriteError::Io {
                path: path.clone(),
                source: e.into_error(),
            })?;
        out.commit()?;
        Ok(written)
    }

    fn encode_error(&self, detail: String) -> WriteError {
        WriteError::Encode {
            path: self.path.clone(),
            frame: Some(self.written),
            detail,
        }
    }
}

/// What goes into one page's IFD besides the pixels.
struct Page {
    width_px: u32,
    height_px: u32,
    description: Option<String>,
    pixel_um: Option<f64>,
}

/// Writes one page: one strip (as ImageJ writes), the description, the pixel size.
fn write_page<C: colortype::ColorType>(
    encoder: &mut TiffEncoder<SharedFile>,
    page: &Page,
    data: &[C::Inner],
) -> tiff::TiffResult<()>
where
    [C::Inner]: tiff::encoder::TiffValue,
{
    let mut image = encoder.new_image::<C>(page.width_px, page.height_px)?;
    image.rows_per_strip(page.height_px)?;
    if let Some(d) = &page.description {
        image
            .encoder()
            .write_tag(Tag::ImageDescription, d.as_str())?;
    }
    if let Some(um) = page.pixel_um.filter(|u| u.is_finite() && *u > 0.0) {
        // Pixels per micrometre as a rational with 1e-6 resolution; ImageJ reads it
        // with `unit=micron` from the description.
        let d = 1_000_000u32;
        let n = (f64::from(d) / um).round().clamp(1.0, f64::from(u32::MAX)) as u32;
        let dir = image.encoder();
        dir.write_tag(Tag::ResolutionUnit, ResolutionUnit::None.to_u16())?;
        dir.write_tag(Tag::XResolution, Rational { n, d })?;
        dir.write_tag(Tag::YResolution, Rational { n, d })?;
    }
    image.write_data(data)
}

/// Writes `frame` as a gray PNG (8- or 16-bit as its container; 12-bit values unscaled).
pub fn write_png(path: impl AsRef<Path>, frame: &Frame) -> Result<(), WriteError> {
    let path = path.as_ref();
    let encode = |detail: String| WriteError::Encode {
        path: path.to_owned(),
        frame: None,
        detail,
    };
    let (w, h) = (frame.width_px, frame.height_px);
    let mut bytes = std::io::Cursor::new(Vec::new());
    let result = match &frame.pixels {
        Pixels::Gray8(v) => image::GrayImage::from_raw(w, h, v.clone())
            .map(|b| b.write_to(&mut bytes, image::ImageFormat::Png)),
        Pixels::Gray16(v) => {
            image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_raw(w, h, v.clone())
                .map(|b| b.write_to(&mut bytes, image::ImageFormat::Png))
        }
    };
    match result {
        None => Err(encode(format!(
            "{} pixels for {w}x{h} px",
            frame.pixels.len()
        ))),
        Some(Ok(())) => Ok(crate::outfile::write_atomic(path, bytes.get_ref())?),
        Some(Err(e)) => Err(encode(e.to_string())),
    }
}

/// A type that writes numbered PNGs into a folder: `<prefix><index>.png`, the index
/// zero-padded to `digits`.
pub struct PngWriter {
    folder: PathBuf,
    prefix: String,
    digits: usize,
}

impl PngWriter {
    /// Writes into `folder` (which must exist) files named `<prefix><index>.png`.
    pub fn new(folder: impl AsRef<Path>, prefix: &str, digits: usize) -> PngWriter {
        PngWriter {
            folder: folder.as_ref().to_owned(),
            prefix: prefix.to_owned(),
            digits,
        }
    }

    /// The file name frame `index` gets.
    pub fn file_name(&self, index: usize) -> String {
        format!("{}{:0width$}.png", self.prefix, index, width = self.digits)
    }

    /// Writes `frame` as `<prefix><index>.png`; returns the file name.
    pub fn write(&self, index: usize, frame: &Frame) -> Result<String, WriteError> {
        let name = self.file_name(index);
        write_png(self.folder.join(&name), frame)?;
        Ok(name)
    }
}

/// A CSV file with a header row, written row by row (RFC 4180 quoting).
pub struct CsvWriter {
    path: PathBuf,
    out: BufWriter<AtomicFile>,
    columns: usize,
    rows: usize,
}

impl CsvWriter {
    /// Starts writing `path` (under a temporary name until [`finish`](Self::finish))
    /// and writes the header.
    pub fn create(path: impl AsRef<Path>, header: &[&str]) -> Result<CsvWriter, WriteError> {
        let path = path.as_ref();
        let file = AtomicFile::create(path)?;
        let mut w = CsvWriter {
            path: path.to_owned(),
            out: BufWriter::new(file),
            columns: header.len(),
            rows: 0,
        };
        w.write_fields(header.iter().copied())?;
        Ok(w)
    }

    /// Writes one row; it must have as many fields as the header.
    pub fn write_row<S: AsRef<str>>(&mut self, fields: &[S]) -> Result<(), WriteError> {
        if fields.len() != self.columns {
            return Err(WriteError::CsvRow {
                path: self.path.clone(),
                row: self.rows + 1,
                expected: self.columns,
                got: fields.len(),
            });
        }
        self.write_fields(fields.iter().map(AsRef::as_ref))?;
        self.rows += 1;
        Ok(())
    }

    /// Flushes the file and renames it to its final name; returns the number of rows
    /// after the header.
    pub fn finish(self) -> Result<usize, WriteError> {
        let file = self.out.into_inner().map_err(|e| WriteError::Io {
            path: self.path.clone(),
            source: e.into_error(),
        })?;
        file.commit()?;
        Ok(self.rows)
    }

    fn write_fields<'a>(
        &mut self,
        fields: impl Iterator<Item = &'a str>,
    ) -> Result<(), WriteError> {
        let mut line = String::new();
        for (i, f) in fields.enumerate() {
            if i > 0 {
                line.push(',');
            }
            line.push_str(&csv_field(f));
        }
        line.push('\n');
        self.out
            .write_all(line.as_bytes())
            .map_err(io_error(&self.path))
    }
}

/// A field, quoted when it holds a comma, a quote or a line break.
fn csv_field(f: &str) -> std::borrow::Cow<'_, str> {
    if f.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", f.replace('"', "\"\"")).into()
    } else {
        f.into()
    }
}

/// A number for a CSV cell: shortest round-trip form, empty for NaN.
pub fn csv_number(x: f64) -> String {
    if x.is_nan() {
        String::new()
    } else {
        format!("{x}")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn csv_fields_are_quoted_only_when_needed() {
        assert_eq!(csv_field("frame_0001.png"), "frame_0001.png");
        assert_eq!(csv_field("a,b"), "\"a,b\"");
        assert_eq!(csv_field("say \"hi\""), "\"say \"\"hi\"\"\"");
        assert_eq!(csv_number(-0.25), "-0.25");
        assert_eq!(csv_number(f64::NAN), "");
    }

    #[test]
    fn imagej_description_names_axis_and_range() {
        let m = ImageJMeta {
            frames: 3,
            axis: StackAxis::Z { spacing_um: 0.01 },
            pixel_um: Some(0.065),
        };
        assert_eq!(
            m.description(8),
            "ImageJ=1.54f\nimages=3\nslices=3\nspacing=0.01\nunit=micron\nloop=false\n"
        );
        let m = ImageJMeta {
            frames: 2,
            axis: StackAxis::Time { interval_s: 0.02 },
            pixel_um: None,
        };
        assert_eq!(
            m.description(12),
            "ImageJ=1.54f\nimages=2\nframes=2\nfinterval=0.02\nloop=false\nmin=0.0\nmax=4095.0\n"
        );
    }
}
