//! Ground truth from a CSV beside the frames: the `stack.csv` that `zfocus sim stack`
//! and `video` write beside their TIFF, or the `labels.csv` of `zfocus sim dataset`
//! (or any CSV with those column names, e.g. from a real piezo sweep).
//!
//! Columns read (others are ignored): `frame` (the frame index) or `file` (an image's
//! file name) to find the row, `time_s`, `defocus_um`, `stage_z_um`, and `pitch_deg`,
//! `roll_deg`, `yaw_deg` together. A row without `defocus_um` gives no ground truth.
//! This file only parses; [`super::TiffStack::with_sidecar`] and
//! [`super::ImageFolder::with_sidecar`] attach the rows to frames.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use super::{FrameError, GroundTruth, Pose};
use crate::table::{Table, TableError};

/// What one CSV row says about one frame.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct SidecarRow {
    /// Capture time, seconds, where given.
    pub time_s: Option<f64>,
    /// Ground truth, where `defocus_um` is given.
    pub truth: Option<GroundTruth>,
}

/// The rows of a sidecar CSV, by frame index and by file name.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Sidecar {
    path: PathBuf,
    by_frame: HashMap<usize, SidecarRow>,
    by_file: HashMap<String, SidecarRow>,
}

impl Sidecar {
    /// Reads `path`. Every error names the file and the line.
    pub fn read(path: impl AsRef<Path>) -> Result<Sidecar, FrameError> {
        let path = path.as_ref();
        let text = crate::infile::read_text(path)?;
        Sidecar::parse(path, &text)
    }

    /// The CSV a stack's rows are conventionally in: `stack.tif` -> `stack.csv`, a folder
    /// -> `folder/labels.csv`; `None` when that file does not exist.
    pub fn beside(path: impl AsRef<Path>) -> Option<PathBuf> {
        let path = path.as_ref();
        let csv = if path.is_dir() {
            path.join("labels.csv")
        } else {
            path.with_extension("csv")
        };
        csv.is_file().then_some(csv)
    }

    /// The file it was read from.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Number of rows.
    pub fn len(&self) -> usize {
        self.by_frame.len().max(self.by_file.len())
    }

    /// Whether there are no rows.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The row for frame `index`.
    pub fn frame(&self, index: usize) -> Option<SidecarRow> {
        self.by_frame.get(&index).copied()
    }

    /// The row for the image file named `name`.
    pub fn file(&self, name: &str) -> Option<SidecarRow> {
        self.by_file.get(name).copied()
    }

    fn parse(path: &Path, text: &str) -> Result<Sidecar, FrameError> {
        let bad = |line: usize, detail: String| FrameError::Sidecar {
            path: path.to_owned(),
            line,
            detail,
        };
        let table = Table::parse(text).map_err(|e| match e {
            TableError::Width {
                line,
                fields,
                header,
            } => bad(
                line as usize,
                format!("{fields} fields, the header has {header}"),
            ),
            TableError::Syntax { line, detail } => bad(line as usize, detail),
            TableError::Empty => bad(1, "empty file: expected a header row".to_owned()),
            // `parse` reads no file.
            TableError::Read(detail) => bad(1, detail),
        })?;
        let col = |name: &str| table.column(name);
        let (frame_col, file_col) = (col("frame"), col("file"));
        if frame_col.is_none() && file_col.is_none() {
            return Err(bad(
                table.header_line() as usize,
                "the header has neither a `frame` nor a `file` column".to_owned(),
            ));
        }
        let (time, defocus, stage) = (col("time_s"), col("defocus_um"), col("stage_z_um"));
        let pose_cols = (col("pitch_deg"), col("roll_deg"), col("yaw_deg"));
        let mut sidecar = Sidecar {
            path: path.to_owned(),
            ..Sidecar::default()
        };
        for row in table.rows() {
            let n = row.line() as usize;
            let number = |c: Option<usize>, name: &str| -> Result<Option<f64>, FrameError> {
                match c.map(|c| row.cell(c)) {
                    None | Some("") => Ok(None),
                    Some(v) => v
                        .parse::<f64>()
                        .ok()
                        .filter(|x| x.is_finite())
                        .map(Some)
                        .ok_or_else(|| bad(n, format!("{name} is `{v}`, not a finite number"))),
                }
            };
            let pose = match (
                number(pose_cols.0, "pitch_deg")?,
                number(pose_cols.1, "roll_deg")?,
                number(pose_cols.2, "yaw_deg")?,
            ) {
                (Some(pitch_deg), Some(roll_deg), Some(yaw_deg)) => Some(Pose {
                    pitch_deg,
                    roll_deg,
                    yaw_deg,
                }),
                _ => None,
            };
            let stage_z_um = number(stage, "stage_z_um")?;
            let entry = SidecarRow {
                time_s: number(time, "time_s")?,
                truth: number(defocus, "defocus_um")?.map(|defocus_um| GroundTruth {
                    defocus_um,
                    stage_z_um,
                    manipulator_um: None,
                    pose,
                }),
            };
            if let Some(c) = frame_col {
                let v = row.cell(c);
                let index = v
                    .parse::<usize>()
                    .map_err(|_| bad(n, format!("frame is `{v}`, not a frame index")))?;
                sidecar.by_frame.insert(index, entry);
            }
            if let Some(c) = file_col {
                sidecar.by_file.insert(row.cell(c).to_owned(), entry);
            }
        }
        Ok(sidecar)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stack_and_label_files_are_read() {
        let s = Sidecar::parse(
            Path::new("s.csv"),
            "frame,time_s,stage_z_um,defocus_um\n0,0,-1,-1.5\n1,0.1,-0.5,\n",
        )
        .unwrap();
        assert_eq!(s.len(), 2);
        let r = s.frame(0).unwrap();
        assert_eq!(r.time_s, Some(0.0));
        assert_eq!(
            r.truth,
            Some(GroundTruth {
                defocus_um: -1.5,
                stage_z_um: Some(-1.0),
                manipulator_um: None,
                pose: None
            })
        );
        // No defocus: a time but no truth.
        assert_eq!(s.frame(1).unwrap().truth, None);

        let s = Sidecar::parse(
            Path::new("labels.csv"),
            "file,class,class_center_um,defocus_um,pitch_deg,roll_deg,yaw_deg\n\"c00,x.png\",0,-1,-1.2,5,-5,90\n",
        )
        .unwrap();
        let t = s.file("c00,x.png").unwrap().truth.unwrap();
        assert_eq!(t.defocus_um, -1.2);
        assert_eq!(t.pose.unwrap().yaw_deg, 90.0);
    }

    #[test]
    fn bad_rows_name_the_line() {
        let e = Sidecar::parse(Path::new("s.csv"), "frame,defocus_um\n0,1\n1,abc\n").unwrap_err();
        assert_eq!(
            e.to_string(),
            "s.csv, line 3: defocus_um is `abc`, not a finite number"
        );
        let e = Sidecar::parse(Path::new("s.csv"), "a,b\n1,2\n").unwrap_err();
        assert!(e
            .to_string()
            .contains("neither a `frame` nor a `file` column"));
        let e = Sidecar::parse(Path::new("s.csv"), "frame,defocus_um\n0\n").unwrap_err();
        assert_eq!(e.to_string(), "s.csv, line 2: 1 fields, the header has 2");
    }
}
