//! `zfocus measure [--roi x,y,w,h] [--json | --csv] FILE...`: every focus measure
//! of `../shared/spec/focus-measures.md` for every frame (a TIFF stack gives one
//! row per page; a folder one row per image, in natural order).
//!
//! Parse ([`MeasureArgs`], clap), validate ([`validate`] into a
//! [`MeasureConfig`], before any file is opened), run ([`run`]: open each FILE as a
//! frame source and feed its frames to a [`MeasureWriter`]).
//!
//! ## How it plugs in (for whoever wires it into the CLI)
//! - `cli/mod.rs`: `pub mod measure;` and, in `TopCommand`,
//!   `Measure(measure::MeasureArgs)` with a `long_about` of [`MEASURE_ABOUT`];
//!   dispatch to [`main`] (`TopCommand::Measure(a) => measure::main(a, USAGE)`),
//!   which validates, runs on stdout and maps errors to exit codes like `stage`
//!   and `sim` (usage errors: 2 via `usage`; failures: 1; `--json` errors as one
//!   `{"error": ...}` object through `output::print_error`).
//! - Frame sources: [`open_source`] turns a FILE into a
//!   `Box<dyn FrameSource>` ([`zfocus::frames::open`]): a folder, a single PNG or
//!   TIFF image, or a TIFF stack; a fifo or a device is refused. [`frame_view`] borrows a [`Frame`]'s pixels as the
//!   [`GrayImage`] the vision code takes (no copy). To measure frames from another
//!   source (the simulated camera, a live camera), call
//!   [`MeasureWriter::write_frame`] with a name, the frame index and the view,
//!   then [`MeasureWriter::finish`] (the tests' `measure_frames` shows the loop
//!   for frames already in memory).
//!
//! Output (stdout): the default is a table for people; `--csv` a header and one
//! row per frame (`file,index,entropy,...`, columns in the spec's order, numbers
//! in Rust's shortest round-trip form); `--json` exactly one object,
//! `{"frames": [{"file": ..., "index": ..., "entropy": ..., ...}]}` with the
//! spec's keys. Table and CSV rows are written as frames are measured; the JSON
//! object is written at the end, so that a failure half-way leaves only the
//! `{"error": ...}` object on stdout.

use std::io::{self, Write};
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::Args;
use serde::Serialize;
use zfocus::frames::{Frame, FrameError, FrameSource, Pixels};
use zfocus::vision::{
    FocusMeasure, FocusMeasures, FocusMeter, GrayImage, Roi, RoiParseError, VisionError,
};

/// `long_about` of `zfocus measure`.
pub const MEASURE_ABOUT: &str = "\
Print every focus measure for every frame of the given files.

FILE is a TIFF stack (one row per page) or a folder of .png/.tif images (one row per
image, in natural order). The nine measures are defined in the project's
spec/focus-measures.md: entropy, gray_variance, normalized_variance,
laplacian_variance, modified_laplacian, tenengrad, brenner, vollath_f4, spectral.

--roi x,y,w,h measures only that rectangle (pixels, x to the right, y down, from the
top-left corner); it must lie inside every frame and be at least 3x3 px.

--json prints exactly one JSON object: {\"frames\": [{\"file\": ..., \"index\": ...,
\"entropy\": ..., ...}]}; errors as {\"error\": \"...\"}. --csv prints a header and one
row per frame.

--entropy-map DIR also writes each frame's local-entropy map (paper 1, Fig. 11c: the
histogram entropy of the --window x --window neighbourhood of every pixel, 0 bits
black to 8 bits white) as DIR/<file stem>-<frame>.png, over the --roi if given.

Example:
  zfocus measure --csv stack.tif > measures.csv
  zfocus measure --roi 64,64,128,128 --entropy-map maps/ frame.png";

/// `zfocus measure`: the command line.
#[derive(Debug, Clone, Args)]
pub struct MeasureArgs {
    /// Measure only this rectangle of every frame: x,y,width,height in pixels from the top-left corner.
    #[arg(long, value_name = "x,y,w,h")]
    pub roi: Option<String>,

    /// Print one JSON object: {"frames": [{"file", "index", "entropy", ...}]}.
    #[arg(long, conflicts_with = "csv")]
    pub json: bool,

    /// Print CSV: a header, then one row per frame.
    #[arg(long)]
    pub csv: bool,

    /// Also write each frame's local-entropy map as a PNG into this folder.
    #[arg(long, value_name = "DIR")]
    pub entropy_map: Option<PathBuf>,

    /// Replace entropy maps that exist. An input is never replaced, with or without it.
    #[arg(long, requires = "entropy_map")]
    pub force: bool,

    /// Side of the entropy map's window, pixels (odd).
    #[arg(long, value_name = "PX", default_value_t = 9)]
    pub window: usize,

    /// TIFF stacks, single PNG or TIFF images, or folders of them.
    #[arg(value_name = "FILE", required = true)]
    pub files: Vec<PathBuf>,
}

/// How the rows are printed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    /// Aligned columns for people.
    Table,
    /// Header and rows, comma-separated.
    Csv,
    /// One JSON object.
    Json,
}

/// `zfocus measure`, validated.
#[derive(Debug, Clone, PartialEq)]
pub struct MeasureConfig {
    /// The rectangle to measure (`None`: the whole frame).
    pub roi: Option<Roi>,
    /// Output format.
    pub format: Format,
    /// The inputs, in order.
    pub files: Vec<PathBuf>,
    /// Where to write entropy maps, and their window (odd, pixels).
    pub entropy_map: Option<(PathBuf, usize)>,
    /// Whether entropy maps that exist may be replaced.
    pub force: bool,
}

impl MeasureConfig {
    /// Whether errors should be printed as JSON.
    pub fn json(&self) -> bool {
        self.format == Format::Json
    }
}

/// What can go wrong in `zfocus measure`; every variant names the input.
#[derive(Debug, thiserror::Error)]
pub enum MeasureError {
    /// `--roi` does not parse.
    #[error("--roi: {0}")]
    RoiSyntax(#[from] RoiParseError),
    /// `--roi` smaller than the 3x3 the measures need.
    #[error(
        "--roi {roi} is {}x{} px: the focus measures need at least 3x3 px; give a larger rectangle",
        roi.width, roi.height
    )]
    RoiTooSmall {
        /// The rectangle given.
        roi: Roi,
    },
    /// `--roi` reaches outside a frame.
    #[error(
        "{file}, frame {index}: --roi {roi} (x,y,w,h) does not lie inside the {width}x{height} px \
         frame; choose x + w <= {width} and y + h <= {height}"
    )]
    RoiOutside {
        /// The input.
        file: String,
        /// The frame.
        index: usize,
        /// The rectangle.
        roi: Roi,
        /// Frame width, pixels.
        width: usize,
        /// Frame height, pixels.
        height: usize,
    },
    /// A frame the measures cannot be computed on (smaller than 3x3, or its
    /// pixels do not match its size).
    #[error("{file}, frame {index}: {source}")]
    Frame {
        /// The input.
        file: String,
        /// The frame.
        index: usize,
        /// Why.
        source: VisionError,
    },
    /// A file or folder that cannot be read.
    #[error(transparent)]
    Source(#[from] FrameError),
    /// `--window` even or zero.
    #[error("--window {0}: the entropy window must be odd and at least 1 px, e.g. 9")]
    Window(usize),
    /// An entropy map could not be written.
    #[error("cannot write the entropy map {path}: {detail}")]
    EntropyMap {
        /// The file.
        path: String,
        /// Why.
        detail: String,
    },
    /// An entropy map that must not be written (it exists, or it is an input).
    #[error(transparent)]
    Refused(#[from] zfocus::outfile::OutputError),
    /// Writing the output failed (e.g. a closed pipe).
    #[error("cannot write the output: {0}")]
    Output(#[from] io::Error),
}

/// Checks the command line before any file is opened.
pub fn validate(args: MeasureArgs) -> Result<MeasureConfig, MeasureError> {
    let roi = match args.roi.as_deref() {
        Some(s) => {
            let roi: Roi = s.parse()?;
            if roi.width < 3 || roi.height < 3 {
                return Err(MeasureError::RoiTooSmall { roi });
            }
            Some(roi)
        }
        None => None,
    };
    let format = match (args.json, args.csv) {
        (true, _) => Format::Json,
        (_, true) => Format::Csv,
        _ => Format::Table,
    };
    if args.window % 2 == 0 {
        return Err(MeasureError::Window(args.window));
    }
    Ok(MeasureConfig {
        roi,
        format,
        files: args.files,
        entropy_map: args.entropy_map.map(|d| (d, args.window)),
        force: args.force,
    })
}

/// Validates and runs `zfocus measure` on stdout; returns the exit code
/// (`usage` for a bad command line, 1 for a failure).
pub fn main(args: MeasureArgs, usage: u8) -> ExitCode {
    let json = args.json;
    let config = match validate(args) {
        Ok(c) => c,
        Err(e) => {
            crate::cli::common::print_error(&e.to_string(), json);
            return ExitCode::from(usage);
        }
    };
    let stdout = io::stdout();
    match run(&config, &mut stdout.lock()) {
        Ok(_) => ExitCode::SUCCESS,
        Err(e) => {
            crate::cli::common::print_error(&e.to_string(), config.json());
            ExitCode::FAILURE
        }
    }
}

/// Measures every frame of every FILE in `config`, writing to `out`; returns the
/// number of frames.
pub fn run(config: &MeasureConfig, out: &mut dyn Write) -> Result<usize, MeasureError> {
    let mut writer = MeasureWriter::new(out, config.format, config.roi);
    // The maps' names depend on the frames, so each is checked as it comes.
    let mut outputs = zfocus::outfile::Outputs::new(config.force)
        .inputs(config.files.iter().map(PathBuf::as_path));
    for path in &config.files {
        let mut source = open_source(path)?;
        let name = path.display().to_string();
        while let Some(frame) = source.next_frame()? {
            let view = frame_view(&frame).map_err(|source| MeasureError::Frame {
                file: name.clone(),
                index: frame.index,
                source,
            })?;
            writer.write_frame(&name, frame.index, &view)?;
            if let Some((dir, window)) = &config.entropy_map {
                write_entropy_map(dir, *window, path, &frame, config.roi, &view, &mut outputs)?;
            }
        }
    }
    writer.finish()
}

/// Writes `DIR/<stem>-<index>.png`: the entropy map of `view` (its `roi` if given).
fn write_entropy_map(
    dir: &Path,
    window: usize,
    input: &Path,
    frame: &Frame,
    roi: Option<Roi>,
    view: &GrayImage,
    outputs: &mut zfocus::outfile::Outputs,
) -> Result<(), MeasureError> {
    let name = input.display().to_string();
    let frame_err = |source| MeasureError::Frame {
        file: name.clone(),
        index: frame.index,
        source,
    };
    let region = match roi {
        Some(r) => view.crop(r).map_err(frame_err)?,
        None => *view,
    };
    let map = zfocus::vision::entropy_map(&region, window).map_err(frame_err)?;
    let stem = input
        .file_stem()
        .map_or_else(|| "frame".into(), |s| s.to_string_lossy().into_owned());
    let path = dir.join(format!("{stem}-{:04}.png", frame.index));
    outputs.check_file(&path)?;
    let fail = |detail: String| MeasureError::EntropyMap {
        path: path.display().to_string(),
        detail,
    };
    std::fs::create_dir_all(dir).map_err(|e| fail(e.to_string()))?;
    let image = Frame {
        index: frame.index,
        timestamp_s: frame.timestamp_s,
        width_px: map.width as u32,
        height_px: map.height as u32,
        bit_depth: 8,
        pixels: Pixels::Gray8(map.to_u8()),
        truth: None,
        notes: Vec::new(),
    };
    zfocus::frames::write::write_png(&path, &image).map_err(|e| fail(e.to_string()))
}

/// A FILE as a frame source: a folder, a single PNG or TIFF image, or a TIFF stack
/// ([`zfocus::frames::open`]).
pub fn open_source(path: &Path) -> Result<Box<dyn FrameSource>, FrameError> {
    zfocus::frames::open(path)
}

/// A frame's pixels as a borrowed [`GrayImage`] (no copy).
pub fn frame_view(frame: &Frame) -> Result<GrayImage<'_>, VisionError> {
    let (w, h) = (frame.width_px as usize, frame.height_px as usize);
    match &frame.pixels {
        Pixels::Gray8(p) => GrayImage::new_u8(w, h, p),
        Pixels::Gray16(p) => GrayImage::new_u16(w, h, p),
    }
}

/// One output row: the frame and its measures (JSON keys of the spec).
#[derive(Debug, Clone, Serialize)]
struct Row {
    file: String,
    index: usize,
    #[serde(flatten)]
    measures: FocusMeasures,
}

/// Writes the measures of one frame after another in one [`Format`].
pub struct MeasureWriter<'w> {
    out: &'w mut dyn Write,
    format: Format,
    roi: Option<Roi>,
    meter: FocusMeter,
    /// JSON rows, written by [`MeasureWriter::finish`].
    rows: Vec<Row>,
    written: usize,
}

/// Width of the table's file column (longer names push their row to the right).
const FILE_COLUMN: usize = 24;
/// Narrowest number column of the table (six significant digits in scientific
/// notation with a sign: `-1.23456e-5`); a column is as wide as its name if that
/// is wider.
const NUMBER_COLUMN: usize = 11;

/// Width of the table column of measure `m`.
fn column_width(m: FocusMeasure) -> usize {
    m.name().len().max(NUMBER_COLUMN)
}

impl<'w> MeasureWriter<'w> {
    /// A writer to `out` (nothing is written until the first frame is measured,
    /// so a command that fails on its first frame prints no header).
    pub fn new(out: &'w mut dyn Write, format: Format, roi: Option<Roi>) -> MeasureWriter<'w> {
        MeasureWriter {
            out,
            format,
            roi,
            meter: FocusMeter::new(),
            rows: Vec::new(),
            written: 0,
        }
    }

    /// The table or CSV header.
    fn write_header(&mut self) -> io::Result<()> {
        match self.format {
            Format::Csv => {
                let names: Vec<&str> = FocusMeasure::ALL.iter().map(|m| m.name()).collect();
                writeln!(self.out, "file,index,{}", names.join(","))
            }
            Format::Table => {
                write!(self.out, "{:<FILE_COLUMN$} {:>5}", "file", "index")?;
                for m in FocusMeasure::ALL {
                    write!(self.out, " {:>width$}", m.name(), width = column_width(m))?;
                }
                writeln!(self.out)
            }
            Format::Json => Ok(()),
        }
    }

    /// Measures frame `index` of `file` (the ROI, if one was given) and writes
    /// its row.
    pub fn write_frame(
        &mut self,
        file: &str,
        index: usize,
        img: &GrayImage,
    ) -> Result<(), MeasureError> {
        let view = match self.roi {
            Some(roi) if !roi.fits_in(img.width(), img.height()) => {
                return Err(MeasureError::RoiOutside {
                    file: file.to_owned(),
                    index,
                    roi,
                    width: img.width(),
                    height: img.height(),
                })
            }
            Some(roi) => img.crop(roi),
            None => Ok(*img),
        };
        let frame_error = |source| MeasureError::Frame {
            file: file.to_owned(),
            index,
            source,
        };
        let measures = self
            .meter
            .measure_all(&view.map_err(frame_error)?)
            .map_err(frame_error)?;
        if self.written == 0 {
            self.write_header()?;
        }
        match self.format {
            Format::Json => self.rows.push(Row {
                file: file.to_owned(),
                index,
                measures,
            }),
            Format::Csv => {
                write!(self.out, "{},{index}", csv_field(file))?;
                for v in measures.values() {
                    write!(self.out, ",{v}")?;
                }
                writeln!(self.out)?;
            }
            Format::Table => {
                write!(self.out, "{file:<FILE_COLUMN$} {index:>5}")?;
                for m in FocusMeasure::ALL {
                    let width = column_width(m);
                    write!(self.out, " {:>width$}", significant(measures.get(m)))?;
                }
                writeln!(self.out)?;
            }
        }
        self.written += 1;
        Ok(())
    }

    /// Writes what is left (the JSON object) and returns the number of frames.
    pub fn finish(mut self) -> Result<usize, MeasureError> {
        if self.written == 0 {
            self.write_header()?;
        }
        if self.format == Format::Json {
            #[derive(Serialize)]
            struct Frames<'r> {
                frames: &'r [Row],
            }
            serde_json::to_writer(&mut *self.out, &Frames { frames: &self.rows })
                .map_err(io::Error::from)?;
            writeln!(self.out)?;
        }
        self.out.flush()?;
        Ok(self.written)
    }
}

/// A CSV field, quoted (RFC 4180) when it holds a comma, quote or line break.
fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_owned()
    }
}

/// `v` with six significant digits: fixed notation from 1e-3 to 1e9, else
/// scientific.
fn significant(v: f64) -> String {
    let a = v.abs();
    if v == 0.0 {
        "0".to_owned()
    } else if (1e-3..1e9).contains(&a) {
        let decimals = (5 - a.log10().floor() as i32).max(0) as usize;
        format!("{v:.decimals$}")
    } else {
        format!("{v:.5e}")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Measures the frames of an iterator of `(file, index, view)` and writes them
    /// to `out`; returns the number of frames.
    fn measure_frames<'a, S: AsRef<str>>(
        frames: impl IntoIterator<Item = (S, usize, GrayImage<'a>)>,
        format: Format,
        roi: Option<Roi>,
        out: &mut dyn Write,
    ) -> Result<usize, MeasureError> {
        let mut writer = MeasureWriter::new(out, format, roi);
        for (file, index, img) in frames {
            writer.write_frame(file.as_ref(), index, &img)?;
        }
        writer.finish()
    }

    fn args(roi: Option<&str>, json: bool, csv: bool) -> MeasureArgs {
        MeasureArgs {
            roi: roi.map(str::to_owned),
            json,
            csv,
            entropy_map: None,
            force: false,
            window: 9,
            files: vec![PathBuf::from("a.tif")],
        }
    }

    /// A deterministic 8-bit test frame.
    fn pixels(w: usize, h: usize, seed: u32) -> Vec<u8> {
        (0..w * h)
            .map(|i| ((i as u32).wrapping_mul(2_654_435_761).wrapping_add(seed) >> 24) as u8)
            .collect()
    }

    fn render(format: Format, roi: Option<Roi>, frames: &[(&str, usize, GrayImage)]) -> String {
        let mut out = Vec::new();
        let n = measure_frames(frames.iter().copied(), format, roi, &mut out).unwrap();
        assert_eq!(n, frames.len());
        String::from_utf8(out).unwrap()
    }

    #[test]
    fn validation_of_the_command_line() {
        let c = validate(args(Some("1,2,30,40"), false, true)).unwrap();
        assert_eq!(c.roi, Some(Roi::new(1, 2, 30, 40)));
        assert_eq!(c.format, Format::Csv);
        assert_eq!(
            validate(args(None, true, false)).unwrap().format,
            Format::Json
        );
        assert_eq!(
            validate(args(None, false, false)).unwrap().format,
            Format::Table
        );
        let e = validate(args(Some("1,2,3"), false, false)).unwrap_err();
        assert!(
            e.to_string()
                .starts_with("--roi: ROI `1,2,3` is not `x,y,w,h`"),
            "{e}"
        );
        let e = validate(args(Some("0,0,2,10"), false, false)).unwrap_err();
        assert_eq!(
            e.to_string(),
            "--roi 0,0,2,10 is 2x10 px: the focus measures need at least 3x3 px; give a larger rectangle"
        );
        let mut even = args(None, false, false);
        even.window = 8;
        let e = validate(even).unwrap_err();
        assert!(e.to_string().starts_with("--window 8: "), "{e}");
    }

    #[test]
    fn json_has_the_spec_keys_per_frame() {
        let (a, b) = (pixels(20, 10, 1), pixels(20, 10, 2));
        let frames = [
            ("a.tif", 0, GrayImage::new_u8(20, 10, &a).unwrap()),
            ("a.tif", 1, GrayImage::new_u8(20, 10, &b).unwrap()),
        ];
        let text = render(Format::Json, None, &frames);
        let v: serde_json::Value = serde_json::from_str(&text).unwrap();
        let rows = v["frames"].as_array().unwrap();
        assert_eq!(rows.len(), 2);
        let keys: Vec<&str> = rows[1]
            .as_object()
            .unwrap()
            .keys()
            .map(String::as_str)
            .collect();
        let mut want = vec!["file", "index"];
        want.extend(FocusMeasure::ALL.iter().map(|m| m.name()));
        assert_eq!(keys, want);
        assert_eq!(rows[1]["file"], "a.tif");
        assert_eq!(rows[1]["index"], 1);
        let m = zfocus::vision::measure_all(&frames[1].2).unwrap();
        assert_eq!(rows[1]["tenengrad"].as_f64(), Some(m.tenengrad));
        assert_eq!(rows[1]["spectral"].as_f64(), Some(m.spectral));
    }

    #[test]
    fn csv_and_table_rows() {
        let a = pixels(16, 12, 3);
        let img = GrayImage::new_u8(16, 12, &a).unwrap();
        let m = zfocus::vision::measure_all(&img).unwrap();
        let text = render(Format::Csv, None, &[("odd,name.tif", 4, img)]);
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(
            lines[0],
            "file,index,entropy,gray_variance,normalized_variance,laplacian_variance,\
             modified_laplacian,tenengrad,brenner,vollath_f4,spectral"
        );
        let fields: Vec<&str> = lines[1].split(',').collect();
        assert_eq!(&fields[..3], &["\"odd", "name.tif\"", "4"]);
        let parsed: Vec<f64> = fields[3..].iter().map(|f| f.parse().unwrap()).collect();
        assert_eq!(parsed, m.values().to_vec(), "round trip");

        let table = render(Format::Table, None, &[("a.tif", 0, img)]);
        let lines: Vec<&str> = table.lines().collect();
        assert!(lines[0].starts_with("file") && lines[0].ends_with("spectral"));
        assert!(lines[1].starts_with("a.tif"));
        assert_eq!(lines[1].split_whitespace().count(), 11);
        assert_eq!(lines[0].len(), lines[1].len(), "columns line up");
    }

    #[test]
    fn roi_is_applied_and_checked_per_frame() {
        let a = pixels(40, 30, 5);
        let img = GrayImage::new_u8(40, 30, &a).unwrap();
        let roi = Roi::new(5, 6, 20, 10);
        let text = render(Format::Json, Some(roi), &[("a.tif", 0, img)]);
        let v: serde_json::Value = serde_json::from_str(&text).unwrap();
        let m = zfocus::vision::measure_all(&img.crop(roi).unwrap()).unwrap();
        assert_eq!(
            v["frames"][0]["gray_variance"].as_f64(),
            Some(m.gray_variance)
        );

        let small = pixels(20, 10, 6);
        let frames = [
            ("a.tif", 0, img),
            ("b.tif", 3, GrayImage::new_u8(20, 10, &small).unwrap()),
        ];
        let mut out = Vec::new();
        let e = measure_frames(frames, Format::Csv, Some(roi), &mut out).unwrap_err();
        assert_eq!(
            e.to_string(),
            "b.tif, frame 3: --roi 5,6,20,10 (x,y,w,h) does not lie inside the 20x10 px frame; \
             choose x + w <= 20 and y + h <= 10"
        );
        // The first frame's row was already written.
        assert_eq!(String::from_utf8(out).unwrap().lines().count(), 2);
    }

    #[test]
    fn a_frame_too_small_names_the_frame() {
        let a = [9u8; 8];
        let frames = [("tiny.tif", 2, GrayImage::new_u8(4, 2, &a).unwrap())];
        let mut out = Vec::new();
        let e = measure_frames(frames, Format::Json, None, &mut out).unwrap_err();
        assert!(
            e.to_string()
                .starts_with("tiny.tif, frame 2: image is 4x2 px"),
            "{e}"
        );
        assert!(out.is_empty(), "JSON is written only at the end");
        for format in [Format::Table, Format::Csv] {
            let mut out = Vec::new();
            assert!(measure_frames(frames, format, None, &mut out).is_err());
            assert!(
                out.is_empty(),
                "{format:?}: no header before a failed first frame"
            );
        }
    }

    #[test]
    fn no_frames_still_gives_well_formed_output() {
        let none: [(&str, usize, GrayImage); 0] = [];
        assert_eq!(render(Format::Json, None, &none), "{\"frames\":[]}\n");
        assert!(render(Format::Csv, None, &none).starts_with("file,index,entropy,"));
    }

    #[test]
    fn numbers_for_people() {
        assert_eq!(significant(0.0), "0");
        assert_eq!(significant(7.155262118087698), "7.15526");
        assert_eq!(significant(108172.20606060605), "108172");
        assert_eq!(significant(0.40199833899792664), "0.401998");
        assert_eq!(significant(8205407107.887955), "8.20541e9");
        assert_eq!(significant(-3.5e-5), "-3.50000e-5");
    }

    #[test]
    fn run_reads_a_tiff_stack_page_by_page() {
        use zfocus::frames::TiffStackWriter;
        let dir = std::env::temp_dir().join(format!("zfocus-measure-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("stack.tif");
        let mut w = TiffStackWriter::create(&path, None).unwrap();
        let pages: Vec<Vec<u16>> = (0..3)
            .map(|k| {
                (0..24 * 16)
                    .map(|i| ((i * 37 + k * 1001) % 4096) as u16)
                    .collect()
            })
            .collect();
        for (k, p) in pages.iter().enumerate() {
            w.write(&Frame {
                index: k,
                timestamp_s: 0.0,
                width_px: 24,
                height_px: 16,
                bit_depth: 12,
                pixels: Pixels::Gray16(p.clone()),
                truth: None,
                notes: Vec::new(),
            })
            .unwrap();
        }
        w.finish().unwrap();
        let maps = dir.join("maps");
        let config = MeasureConfig {
            roi: None,
            format: Format::Json,
            files: vec![path.clone()],
            entropy_map: Some((maps.clone(), 5)),
            force: false,
        };
        let mut out = Vec::new();
        assert_eq!(run(&config, &mut out).unwrap(), 3);
        // One entropy map per page, equal to the library's map of that page.
        for (k, p) in pages.iter().enumerate() {
            let png = image::open(maps.join(format!("stack-{k:04}.png")))
                .unwrap()
                .to_luma8();
            assert_eq!(png.dimensions(), (24, 16));
            let want =
                zfocus::vision::entropy_map(&GrayImage::new_u16(24, 16, p).unwrap(), 5).unwrap();
            assert_eq!(png.as_raw(), &want.to_u8());
            assert!(
                png.as_raw().iter().any(|&v| v > 0),
                "page {k}: an all-black map"
            );
        }
        let v: serde_json::Value = serde_json::from_slice(&out).unwrap();
        for (k, p) in pages.iter().enumerate() {
            let m = zfocus::vision::measure_all(&GrayImage::new_u16(24, 16, p).unwrap()).unwrap();
            assert_eq!(v["frames"][k]["index"], k);
            assert_eq!(
                v["frames"][k]["laplacian_variance"].as_f64(),
                Some(m.laplacian_variance)
            );
        }
        let missing = MeasureConfig {
            files: vec![dir.join("missing.tif")],
            entropy_map: None,
            ..config
        };
        let e = run(&missing, &mut Vec::new()).unwrap_err();
        assert!(e.to_string().contains("missing.tif"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
