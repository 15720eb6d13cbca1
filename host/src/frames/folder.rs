//! A folder of PNG and TIFF images read as one sequence, in natural order
//! (`frame2.png` before `frame10.png`), as cameras and `zfocus sim dataset` name them.
//!
//! Every page of every file is a frame (a multi-page TIFF contributes all its pages,
//! as Micro-Manager's split acquisitions need), and all frames must have the first
//! one's size. PNGs are decoded with `image`, TIFFs with [`TiffStack`]. Only the
//! folder's own files are read, not its subfolders.

use std::cmp::Ordering;
use std::path::{Path, PathBuf};

use super::tiff_stack::{TiffStack, DEFAULT_FRAME_INTERVAL_S};
use super::{check_size, luma, Frame, FrameError, FrameNote, FrameSource, Pixels, Sidecar};

/// The images of one folder.
#[derive(Debug)]
pub struct ImageFolder {
    folder: PathBuf,
    files: Vec<PathBuf>,
    /// Next file to open.
    next_file: usize,
    /// The TIFF being read, when a file has pages left.
    open_tiff: Option<TiffStack>,
    /// Next frame's index.
    next_index: usize,
    size: Option<(u32, u32)>,
    interval_s: f64,
    /// Rows by file name: capture times and ground truth.
    sidecar: Option<Sidecar>,
    /// Whether the files were given by name ([`ImageFolder::from_files`]).
    named_files: bool,
}

/// Whether `path` names an image this source reads, by its extension.
fn is_image(path: &Path) -> bool {
    matches!(kind(path), Some(Kind::Png | Kind::Tiff))
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    Png,
    Tiff,
}

fn kind(path: &Path) -> Option<Kind> {
    let ext = path.extension()?.to_str()?.to_ascii_lowercase();
    match ext.as_str() {
        "png" => Some(Kind::Png),
        "tif" | "tiff" => Some(Kind::Tiff),
        _ => None,
    }
}

impl ImageFolder {
    /// Lists the `.png`, `.tif` and `.tiff` files (any case) in `folder`, in natural order.
    pub fn open(folder: impl AsRef<Path>) -> Result<ImageFolder, FrameError> {
        let folder = folder.as_ref();
        let unreadable = |source| FrameError::Unreadable {
            path: folder.to_owned(),
            source,
        };
        let mut files = Vec::new();
        for entry in std::fs::read_dir(folder).map_err(unreadable)? {
            let path = entry.map_err(unreadable)?.path();
            if path.is_file() && is_image(&path) {
                files.push(path);
            }
        }
        if files.is_empty() {
            return Err(FrameError::EmptyFolder {
                path: folder.to_owned(),
            });
        }
        files.sort_by(|a, b| {
            let name = |p: &PathBuf| {
                p.file_name()
                    .map(|n| n.to_string_lossy().into_owned())
                    .unwrap_or_default()
            };
            natural_cmp(&name(a), &name(b))
        });
        Ok(ImageFolder::of(folder.to_owned(), files))
    }

    fn of(folder: PathBuf, files: Vec<PathBuf>) -> ImageFolder {
        ImageFolder {
            folder,
            files,
            next_file: 0,
            open_tiff: None,
            next_index: 0,
            size: None,
            interval_s: DEFAULT_FRAME_INTERVAL_S,
            sidecar: None,
            named_files: false,
        }
    }

    /// The given image files (`.png`, `.tif`, `.tiff`), read in the order given, as one
    /// source; e.g. the FILE arguments of `zfocus classify`. Every file must exist and be
    /// one of those kinds.
    pub fn from_files(files: Vec<PathBuf>) -> Result<ImageFolder, FrameError> {
        let Some(first) = files.first() else {
            return Err(FrameError::EmptyFolder {
                path: PathBuf::from("(no files given)"),
            });
        };
        for f in &files {
            if !f.is_file() {
                return Err(FrameError::Unreadable {
                    path: f.clone(),
                    source: std::io::Error::new(std::io::ErrorKind::NotFound, "not a file"),
                });
            }
            if !is_image(f) {
                return Err(FrameError::Undecodable {
                    path: f.clone(),
                    frame: None,
                    detail: "not a .png, .tif or .tiff file".into(),
                });
            }
        }
        let folder = first.parent().map(Path::to_owned).unwrap_or_default();
        Ok(ImageFolder {
            named_files: true,
            ..ImageFolder::of(folder, files)
        })
    }

    /// Sets the interval between frames, seconds, for files that record no capture
    /// time (the timestamp is then `index * interval_s`). Ignored unless finite and > 0.
    pub fn with_frame_interval_s(mut self, interval_s: f64) -> ImageFolder {
        if interval_s.is_finite() && interval_s > 0.0 {
            self.interval_s = interval_s;
        }
        self
    }

    /// Takes each image's capture time (`time_s`) and ground truth from `sidecar`'s row
    /// whose `file` is the image's file name (the first page, for a multi-page TIFF),
    /// e.g. the `labels.csv` of `zfocus sim dataset` (see [`Sidecar::beside`]).
    pub fn with_sidecar(mut self, sidecar: Sidecar) -> ImageFolder {
        self.sidecar = Some(sidecar);
        self
    }

    /// The image files, in the order they are read.
    pub fn files(&self) -> &[PathBuf] {
        &self.files
    }

    fn read_png(&mut self, path: &Path) -> Result<Frame, FrameError> {
        let index = self.next_index;
        let undecodable = |detail: String| FrameError::Undecodable {
            path: path.to_owned(),
            frame: Some(index),
            detail,
        };
        let reader = image::ImageReader::open(path).map_err(|source| FrameError::Unreadable {
            path: path.to_owned(),
            source,
        })?;
        let reader = reader
            .with_guessed_format()
            .map_err(|source| FrameError::Unreadable {
                path: path.to_owned(),
                source,
            })?;
        let img = reader.decode().map_err(|e| match e {
            image::ImageError::Unsupported(u) => FrameError::UnsupportedPixels {
                path: path.to_owned(),
                frame: index,
                pixel_type: u.to_string(),
            },
            other => undecodable(other.to_string()),
        })?;
        let dims = (img.width(), img.height());
        match self.size {
            Some(first) => check_size(path, index, first, dims)?,
            None => self.size = Some(dims),
        }
        let (pixels, from) =
            dynamic_to_gray(img).map_err(|pixel_type| FrameError::UnsupportedPixels {
                path: path.to_owned(),
                frame: index,
                pixel_type,
            })?;
        let mut notes: Vec<FrameNote> = from
            .map(|from| FrameNote::ConvertedToGray { from })
            .into_iter()
            .collect();
        notes.push(FrameNote::TimestampAssumed);
        Ok(Frame {
            index,
            timestamp_s: index as f64 * self.interval_s,
            width_px: dims.0,
            height_px: dims.1,
            bit_depth: pixels.container_bits(),
            pixels,
            truth: None,
            notes,
        })
    }
}

/// Gray pixels of a decoded PNG, and what it was if it was colour.
fn dynamic_to_gray(img: image::DynamicImage) -> Result<(Pixels, Option<String>), String> {
    use image::DynamicImage as D;
    let rgb8 = |v: &[u8], n: usize| -> Vec<u8> {
        v.chunks_exact(n)
            .map(|p| luma(p[0].into(), p[1].into(), p[2].into()) as u8)
            .collect()
    };
    let rgb16 = |v: &[u16], n: usize| -> Vec<u16> {
        v.chunks_exact(n)
            .map(|p| luma(p[0].into(), p[1].into(), p[2].into()) as u16)
            .collect()
    };
    Ok(match img {
        D::ImageLuma8(b) => (Pixels::Gray8(b.into_raw()), None),
        D::ImageLuma16(b) => (Pixels::Gray16(b.into_raw()), None),
        D::ImageLumaA8(b) => (
            Pixels::Gray8(b.into_raw().chunks_exact(2).map(|p| p[0]).collect()),
            Some("8-bit gray + alpha".to_owned()),
        ),
        D::ImageLumaA16(b) => (
            Pixels::Gray16(b.into_raw().chunks_exact(2).map(|p| p[0]).collect()),
            Some("16-bit gray + alpha".to_owned()),
        ),
        D::ImageRgb8(b) => (Pixels::Gray8(rgb8(b.as_raw(), 3)), Some("RGB 8-bit".into())),
        D::ImageRgba8(b) => (
            Pixels::Gray8(rgb8(b.as_raw(), 4)),
            Some("RGBA 8-bit".into()),
        ),
        D::ImageRgb16(b) => (
            Pixels::Gray16(rgb16(b.as_raw(), 3)),
            Some("RGB 16-bit".into()),
        ),
        D::ImageRgba16(b) => (
            Pixels::Gray16(rgb16(b.as_raw(), 4)),
            Some("RGBA 16-bit".into()),
        ),
        other => return Err(format!("{:?}", other.color())),
    })
}

impl FrameSource for ImageFolder {
    fn next_frame(&mut self) -> Result<Option<Frame>, FrameError> {
        let frame = self.next_untagged()?;
        Ok(frame.map(|(mut frame, file, first_page)| {
            let row = self
                .sidecar
                .as_ref()
                .filter(|_| first_page)
                .and_then(|s| s.file(&file));
            if let Some(row) = row {
                if let Some(t) = row.time_s {
                    frame.timestamp_s = t;
                    frame.notes.retain(|n| *n != FrameNote::TimestampAssumed);
                }
                frame.truth = row.truth;
            }
            frame
        }))
    }

    fn remaining(&self) -> Option<usize> {
        // Multi-page TIFFs make the count unknown until they are opened; with only
        // single-image files it is the number of files left.
        let tiffs_left = self.files[self.next_file..]
            .iter()
            .any(|p| kind(p) == Some(Kind::Tiff));
        let later = self.files.len() - self.next_file;
        match (&self.open_tiff, tiffs_left) {
            (_, true) => None,
            (Some(tiff), false) => tiff.remaining().map(|n| n + later),
            (None, false) => Some(later),
        }
    }

    fn describe(&self) -> String {
        match self.files.as_slice() {
            // A single file given by name (`from_files`) is named, not its folder.
            [one] if self.named_files => one.display().to_string(),
            _ => self.folder.display().to_string(),
        }
    }
}

impl ImageFolder {
    /// The next frame, its file's name, and whether it is the file's first page.
    fn next_untagged(&mut self) -> Result<Option<(Frame, String, bool)>, FrameError> {
        loop {
            if let Some(tiff) = self.open_tiff.as_mut() {
                let first_page = tiff.remaining() == Some(tiff.len());
                let file = file_name(tiff.path());
                if let Some(mut frame) = tiff.next_frame()? {
                    self.size = tiff.size();
                    self.next_index += 1;
                    // A TIFF without recorded times is timed by this folder's interval.
                    if frame.notes.contains(&FrameNote::TimestampAssumed) {
                        frame.timestamp_s = frame.index as f64 * self.interval_s;
                    }
                    return Ok(Some((frame, file, first_page)));
                }
                self.open_tiff = None;
            }
            let Some(path) = self.files.get(self.next_file).cloned() else {
                return Ok(None);
            };
            self.next_file += 1;
            match kind(&path) {
                Some(Kind::Tiff) => {
                    self.open_tiff = Some(TiffStack::open_in_sequence(
                        &path,
                        self.next_index,
                        self.size,
                        self.interval_s,
                    )?);
                }
                _ => {
                    let frame = self.read_png(&path)?;
                    self.next_index += 1;
                    return Ok(Some((frame, file_name(&path), true)));
                }
            }
        }
    }
}

fn file_name(path: &Path) -> String {
    path.file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default()
}

/// Natural order of file names: runs of digits compare as numbers (`f2` < `f10`),
/// everything else as text, case-insensitively first; ties are broken so that the
/// order is total (`f02` before `f2`, `F1` before `f1`).
pub fn natural_cmp(a: &str, b: &str) -> Ordering {
    let (mut x, mut y) = (a, b);
    loop {
        match (x.is_empty(), y.is_empty()) {
            (true, true) => return a.cmp(b),
            (true, false) => return Ordering::Less,
            (false, true) => return Ordering::Greater,
            _ => {}
        }
        let (cx, rest_x) = chunk(x);
        let (cy, rest_y) = chunk(y);
        let o = compare_chunks(cx, cy);
        if o != Ordering::Equal {
            return o;
        }
        x = rest_x;
        y = rest_y;
    }
}

/// Splits off a leading run of ASCII digits, or of anything else.
fn chunk(s: &str) -> (&str, &str) {
    let digits = s.starts_with(|c: char| c.is_ascii_digit());
    let end = s
        .find(|c: char| c.is_ascii_digit() != digits)
        .unwrap_or(s.len());
    s.split_at(end)
}

fn compare_chunks(a: &str, b: &str) -> Ordering {
    let a_num = a.starts_with(|c: char| c.is_ascii_digit());
    let b_num = b.starts_with(|c: char| c.is_ascii_digit());
    match (a_num, b_num) {
        (true, true) => {
            // Compare as numbers of any length: strip leading zeros, then the
            // longer is larger, then digit by digit.
            let ta = a.trim_start_matches('0');
            let tb = b.trim_start_matches('0');
            ta.len().cmp(&tb.len()).then_with(|| ta.cmp(tb))
        }
        // Digits before letters, as in most file managers.
        (true, false) => Ordering::Less,
        (false, true) => Ordering::Greater,
        (false, false) => a.to_lowercase().cmp(&b.to_lowercase()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sorted(names: &[&str]) -> Vec<String> {
        let mut v: Vec<String> = names.iter().map(|s| s.to_string()).collect();
        v.sort_by(|a, b| natural_cmp(a, b));
        v
    }

    #[test]
    fn numbers_sort_by_value() {
        assert_eq!(
            sorted(&["file10.png", "file2.png", "file1.png", "file02.png"]),
            ["file1.png", "file02.png", "file2.png", "file10.png"]
        );
        assert_eq!(
            sorted(&["img_100_z3", "img_100_z20", "img_99_z50"]),
            ["img_99_z50", "img_100_z3", "img_100_z20"]
        );
        assert_eq!(natural_cmp("a", "a"), Ordering::Equal);
        assert_eq!(natural_cmp("a", "ab"), Ordering::Less);
    }

    #[test]
    fn huge_numbers_do_not_overflow() {
        let big = "frame123456789012345678901234567890.png";
        assert_eq!(natural_cmp("frame9.png", big), Ordering::Less);
    }

    #[test]
    fn case_is_ignored_then_breaks_ties() {
        assert_eq!(
            sorted(&["b.png", "A.png", "a.png"]),
            ["A.png", "a.png", "b.png"]
        );
    }

    #[test]
    fn only_images_count() {
        assert!(is_image(Path::new("x/a.PNG")));
        assert!(is_image(Path::new("a.tiff")));
        assert!(is_image(Path::new("a.TIF")));
        assert!(!is_image(Path::new("labels.csv")));
        assert!(!is_image(Path::new("noext")));
    }
}
