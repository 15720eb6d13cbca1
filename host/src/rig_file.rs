//! A rig file (`--rig FILE`): the devices a rig is made of, written once and named by
//! every command, instead of repeating `--port`, `--piezo`, `--manipulator` and
//! `--camera` on each command line.
//!
//! ```toml
//! # A lab's rig: a PI piezo controller and a Sutter MP-285, and the camera.
//! piezo = "pi-gcs:/dev/ttyUSB0"
//! manipulator = "mp285:/dev/ttyUSB1"
//! camera = "gige:ZF01"
//! ```
//!
//! or `port = "/dev/ttyACM0"` for a zfocus controller (then no `piezo`/`manipulator`).
//! Unknown keys are refused (a misspelt key must not leave an axis unnamed), each device
//! is checked as its flag would be, and the file is read through [`crate::infile`].
//!
//! Flags given on the command line win over the file, key by key: `--manipulator`
//! replaces the file's manipulator and keeps its piezo; `--port` replaces the file's
//! devices, and `--piezo`/`--manipulator` its `port`.
//!
//! This module owns the file's format and the merge; it opens nothing.

use std::path::{Path, PathBuf};

use serde::Deserialize;
use zfocus_protocol::Axis;

use crate::composite::{DeviceSpec, SpecError};
use crate::infile::{self, InputError};

/// The devices of a rig, as the file names them (each optional).
#[derive(Debug, Clone, Default, PartialEq, Eq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RigFile {
    /// A zfocus controller's serial port.
    pub port: Option<String>,
    /// A vendor piezo controller, `KIND:PATH` (as `--piezo`).
    pub piezo: Option<String>,
    /// A vendor manipulator controller, `KIND:PATH` (as `--manipulator`).
    pub manipulator: Option<String>,
    /// The live camera, `gige` or `gige:ID` (as `--camera`).
    pub camera: Option<String>,
}

/// Why a rig file was not taken.
#[derive(Debug, thiserror::Error)]
pub enum RigFileError {
    /// Not readable, not a regular file, too large or not UTF-8.
    #[error(transparent)]
    Input(#[from] InputError),
    /// Not TOML, or an unknown key, or a value of the wrong type.
    #[error("rig file {}: {why}", path.display())]
    Syntax {
        /// The file.
        path: PathBuf,
        /// The parser's message (with the line).
        why: String,
    },
    /// A device that would be refused on the command line.
    #[error("rig file {}: {key}: {problem}", path.display())]
    Device {
        /// The file.
        path: PathBuf,
        /// The key.
        key: &'static str,
        /// What is wrong with it.
        problem: SpecError,
    },
    /// A key given an empty string.
    #[error("rig file {}: {key} is empty", path.display())]
    Empty {
        /// The file.
        path: PathBuf,
        /// The key.
        key: &'static str,
    },
    /// Both a zfocus controller and vendor controllers.
    #[error("rig file {}: `port` names a zfocus controller, `piezo`/`manipulator` vendor controllers; a rig has one or the other", path.display())]
    PortAndVendor {
        /// The file.
        path: PathBuf,
    },
    /// No device at all.
    #[error("rig file {}: names no device (port, piezo or manipulator)", path.display())]
    NoDevice {
        /// The file.
        path: PathBuf,
    },
}

impl RigFile {
    /// Reads and checks the rig file at `path`.
    pub fn read(path: &Path) -> Result<RigFile, RigFileError> {
        let text = infile::read_text(path)?;
        Self::parse(&text, path)
    }

    /// Parses and checks `text` (from `path`, for messages).
    pub fn parse(text: &str, path: &Path) -> Result<RigFile, RigFileError> {
        let file: RigFile = toml::from_str(text).map_err(|e| RigFileError::Syntax {
            path: path.to_owned(),
            why: e.to_string().trim_end().to_owned(),
        })?;
        for (key, value) in [
            ("port", &file.port),
            ("piezo", &file.piezo),
            ("manipulator", &file.manipulator),
            ("camera", &file.camera),
        ] {
            if value.as_deref().is_some_and(|v| v.trim().is_empty()) {
                return Err(RigFileError::Empty {
                    path: path.to_owned(),
                    key,
                });
            }
        }
        for (key, value, axis) in [
            ("piezo", &file.piezo, Axis::Piezo),
            ("manipulator", &file.manipulator, Axis::Manipulator),
        ] {
            if let Some(v) = value {
                DeviceSpec::parse(v, axis).map_err(|problem| RigFileError::Device {
                    path: path.to_owned(),
                    key,
                    problem,
                })?;
            }
        }
        let vendor = file.piezo.is_some() || file.manipulator.is_some();
        if file.port.is_some() && vendor {
            return Err(RigFileError::PortAndVendor {
                path: path.to_owned(),
            });
        }
        if file.port.is_none() && !vendor {
            return Err(RigFileError::NoDevice {
                path: path.to_owned(),
            });
        }
        Ok(file)
    }

    /// Fills what the command line left out from the file (see the module doc): the
    /// command line's `port`, `piezo`, `manipulator` and `camera` flags, in and out.
    pub fn fill(
        &self,
        port: &mut Option<String>,
        piezo: &mut Option<String>,
        manipulator: &mut Option<String>,
        camera: &mut Option<String>,
    ) {
        let cli_port = port.is_some();
        let cli_vendor = piezo.is_some() || manipulator.is_some();
        if !cli_port {
            if !cli_vendor {
                port.clone_from(&self.port);
            }
            if piezo.is_none() {
                piezo.clone_from(&self.piezo);
            }
            if manipulator.is_none() {
                manipulator.clone_from(&self.manipulator);
            }
        }
        if camera.is_none() {
            camera.clone_from(&self.camera);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<RigFile, RigFileError> {
        RigFile::parse(text, Path::new("rig.toml"))
    }

    type Flags = (
        Option<String>,
        Option<String>,
        Option<String>,
        Option<String>,
    );

    fn filled(file: &RigFile, mut f: Flags) -> Flags {
        file.fill(&mut f.0, &mut f.1, &mut f.2, &mut f.3);
        f
    }

    fn s(v: &str) -> Option<String> {
        Some(v.to_owned())
    }

    #[test]
    fn a_vendor_rig_and_a_zfocus_rig_parse() {
        let f = parse(
            "# the lab's rig\npiezo = \"pi-gcs:/dev/ttyUSB0\"\nmanipulator = \"mp285:/dev/ttyUSB1\"\ncamera = \"gige:ZF01\"\n",
        )
        .expect("vendor rig");
        assert_eq!(f.piezo.as_deref(), Some("pi-gcs:/dev/ttyUSB0"));
        assert_eq!(f.manipulator.as_deref(), Some("mp285:/dev/ttyUSB1"));
        assert_eq!(f.camera.as_deref(), Some("gige:ZF01"));
        assert_eq!(f.port, None);
        let z = parse("port = \"/dev/ttyACM0\"").expect("zfocus rig");
        assert_eq!(z.port.as_deref(), Some("/dev/ttyACM0"));
    }

    #[test]
    fn mistakes_are_refused_with_the_file_and_the_key() {
        let cases = [
            ("pizeo = \"pi-gcs:/dev/x\"", "unknown field `pizeo`"),
            ("piezo = 3", "invalid type"),
            (
                "piezo = \"mp285:/dev/x\"",
                "piezo: `mp285:/dev/x` drives the manipulator",
            ),
            (
                "manipulator = \"e-709:/dev/x\"",
                "unknown controller `e-709`",
            ),
            ("piezo = \"pi-gcs\"", "is not KIND:PATH"),
            ("port = \"\"", "port is empty"),
            (
                "port = \"/dev/ttyACM0\"\npiezo = \"pi-gcs:/dev/x\"",
                "a rig has one or the other",
            ),
            ("camera = \"gige\"", "names no device"),
            ("", "names no device"),
            ("piezo = \"pi-gcs:/dev/x", "rig file rig.toml:"),
        ];
        for (text, want) in cases {
            let e = parse(text).expect_err(text).to_string();
            assert!(e.starts_with("rig file rig.toml"), "{text:?}: {e}");
            assert!(e.contains(want), "{text:?}: {e}");
        }
    }

    #[test]
    fn the_command_line_wins_key_by_key() {
        let file = parse("piezo = \"pi-gcs:/p\"\nmanipulator = \"mp285:/m\"\ncamera = \"gige\"")
            .expect("file");
        assert_eq!(
            filled(&file, (None, None, None, None)),
            (None, s("pi-gcs:/p"), s("mp285:/m"), s("gige"))
        );
        assert_eq!(
            filled(&file, (None, None, s("mpc200:/n"), s("gige:CAM2"))),
            (None, s("pi-gcs:/p"), s("mpc200:/n"), s("gige:CAM2")),
            "--manipulator replaces the file's and keeps its piezo"
        );
        assert_eq!(
            filled(&file, (s("/dev/ttyACM0"), None, None, None)),
            (s("/dev/ttyACM0"), None, None, s("gige")),
            "--port replaces the file's vendor controllers"
        );
        let zfocus = parse("port = \"/dev/ttyACM0\"").expect("file");
        assert_eq!(
            filled(&zfocus, (None, s("pi-gcs:/p"), None, None)),
            (None, s("pi-gcs:/p"), None, None),
            "--piezo replaces the file's port"
        );
        assert_eq!(
            filled(&zfocus, (None, None, None, None)),
            (s("/dev/ttyACM0"), None, None, None)
        );
    }

    #[test]
    fn a_file_that_is_not_a_regular_file_is_not_read() {
        let e = RigFile::read(Path::new("/dev/null")).expect_err("a device");
        assert!(e.to_string().contains("not a regular file"), "{e}");
        let dir = std::env::temp_dir().join(format!("zfocus-rigfile-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let path = dir.join("rig.toml");
        std::fs::write(&path, b"piezo = \"pi-gcs:/dev/\xff\"").expect("write");
        let e = RigFile::read(&path).expect_err("not UTF-8");
        assert!(!e.to_string().is_empty());
        std::fs::write(&path, "manipulator = \"mpc200:/dev/ttyUSB3\"\n").expect("write");
        assert_eq!(
            RigFile::read(&path).expect("read").manipulator.as_deref(),
            Some("mpc200:/dev/ttyUSB3")
        );
        std::fs::remove_dir_all(&dir).expect("clean up");
    }
}
