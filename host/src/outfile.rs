//! Outputs that never lose a file: the checks a command makes on its output paths
//! before any work starts ([`Outputs`]), and the writers that put a file or a folder
//! in place only when it is complete ([`AtomicFile`], [`AtomicFolder`]).
//!
//! - An output that exists is refused unless the user passed `--force`.
//! - An output that is one of the command's inputs (the same file, however named:
//!   compared by device and inode, through symbolic and hard links) is refused even with
//!   `--force`, and so is an output folder that holds an input.
//! - Every file is written to a hidden temporary name in its own folder (so the rename
//!   cannot cross file systems) and renamed over the final name when complete; the
//!   temporary name is registered with [`crate::interrupt::TempFiles`], so SIGINT or
//!   SIGTERM removes it, and dropping an unfinished writer removes it too.
//!
//! This module owns output paths. It must not decide what goes into a file.

use std::ffi::OsStr;
use std::fs::File;
use std::io::{Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use crate::interrupt::TempFiles;

/// Why an output cannot be written where asked. Every variant names the path and the fix.
#[derive(Debug, thiserror::Error)]
pub enum OutputError {
    /// The output exists and `--force` was not given.
    #[error("{} already exists: pass --force to replace it, or choose another name", path.display())]
    Exists {
        /// The output.
        path: PathBuf,
    },
    /// The output is one of the command's inputs.
    #[error(
        "{} is also an input of this command ({}): choose another name for the output \
         (--force never replaces an input)",
        path.display(),
        input.display()
    )]
    IsInput {
        /// The output.
        path: PathBuf,
        /// The input it names, as the user gave it.
        input: PathBuf,
    },
    /// An output folder holds one of the command's inputs.
    #[error(
        "the output folder {} holds {}, an input of this command: choose another folder \
         (--force never replaces an input)",
        folder.display(),
        input.display()
    )]
    HoldsInput {
        /// The output folder.
        folder: PathBuf,
        /// The input inside it, as the user gave it.
        input: PathBuf,
    },
    /// Two outputs of one command name the same file.
    #[error("{} is named twice as an output of this command: choose another name for one of them", path.display())]
    Twice {
        /// The output.
        path: PathBuf,
    },
    /// A file was asked for where a folder is, or a folder where a file is.
    #[error("{} is {what}: choose another name", path.display())]
    WrongKind {
        /// The output.
        path: PathBuf,
        /// What it is, e.g. "a folder, not a file".
        what: &'static str,
    },
    /// A folder that is to be replaced holds something the command did not write.
    #[error(
        "{} holds {}, which this command does not write; it is not replaced even with \
         --force: choose another (new or empty) folder",
        folder.display(),
        entry.display()
    )]
    Foreign {
        /// The output folder.
        folder: PathBuf,
        /// The entry in it.
        entry: PathBuf,
    },
    /// Creating, writing or renaming failed.
    #[error("cannot write {}: {source}", path.display())]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
}

fn io(path: &Path) -> impl Fn(std::io::Error) -> OutputError + '_ {
    move |source| OutputError::Io {
        path: path.to_owned(),
        source,
    }
}

/// The identity of an existing file: device and inode on Unix (the same file through
/// any link), the canonical path elsewhere.
#[derive(Debug, Clone, PartialEq, Eq)]
struct FileId(#[cfg(unix)] (u64, u64), #[cfg(not(unix))] PathBuf);

impl FileId {
    fn of(path: &Path) -> Option<FileId> {
        #[cfg(unix)]
        {
            use std::os::unix::fs::MetadataExt as _;
            let m = std::fs::metadata(path).ok()?;
            Some(FileId((m.dev(), m.ino())))
        }
        #[cfg(not(unix))]
        {
            Some(FileId(std::fs::canonicalize(path).ok()?))
        }
    }
}

/// A command's output policy: whether `--force` was given, and its inputs, which no
/// output may replace. Check every output with it before any work starts.
#[derive(Debug, Clone, Default)]
pub struct Outputs {
    force: bool,
    /// Inputs as given, with their identity and canonical path.
    inputs: Vec<(PathBuf, FileId, PathBuf)>,
    /// Outputs checked so far, as [`normal`] paths.
    claimed: Vec<PathBuf>,
}

/// `path` with its folder canonicalised (where it exists), to compare outputs that
/// may not exist yet.
fn normal(path: &Path) -> PathBuf {
    let parent = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    match (std::fs::canonicalize(parent), path.file_name()) {
        (Ok(dir), Some(name)) => dir.join(name),
        _ => path.to_owned(),
    }
}

impl Outputs {
    /// A policy; `force`: existing outputs may be replaced (never inputs).
    pub fn new(force: bool) -> Outputs {
        Outputs {
            force,
            inputs: Vec::new(),
            claimed: Vec::new(),
        }
    }

    /// Whether `--force` was given.
    pub fn force(&self) -> bool {
        self.force
    }

    /// Adds an input that no output may replace. A folder adds the files directly in
    /// it (the frames a folder source reads). A path that does not exist adds nothing
    /// (reading it will fail with its own message).
    pub fn input(mut self, path: &Path) -> Outputs {
        self.add_input(path);
        if path.is_dir() {
            if let Ok(entries) = std::fs::read_dir(path) {
                for entry in entries.flatten() {
                    let p = entry.path();
                    if p.is_file() {
                        self.add_input(&p);
                    }
                }
            }
        }
        self
    }

    /// Adds every path of `paths` as [`input`](Self::input).
    pub fn inputs<'a>(self, paths: impl IntoIterator<Item = &'a Path>) -> Outputs {
        paths.into_iter().fold(self, Outputs::input)
    }

    fn add_input(&mut self, path: &Path) {
        if let (Some(id), Ok(canonical)) = (FileId::of(path), std::fs::canonicalize(path)) {
            self.inputs.push((path.to_owned(), id, canonical));
        }
    }

    /// Claims `path` as an output that is updated in place (read, then written whole,
    /// e.g. a model set): it may exist, but no other output may name it.
    pub fn claim(&mut self, path: &Path) -> Result<(), OutputError> {
        let n = normal(path);
        if self.claimed.contains(&n) {
            return Err(OutputError::Twice {
                path: path.to_owned(),
            });
        }
        self.claimed.push(n);
        Ok(())
    }

    /// Checks the output file `path`: not an input, not a folder, not named by another
    /// output, and new unless `--force` was given.
    pub fn check_file(&mut self, path: &Path) -> Result<(), OutputError> {
        let n = normal(path);
        if self.claimed.contains(&n) {
            return Err(OutputError::Twice {
                path: path.to_owned(),
            });
        }
        self.claimed.push(n);
        if let Some(id) = FileId::of(path) {
            if let Some((input, ..)) = self.inputs.iter().find(|(_, i, _)| *i == id) {
                return Err(OutputError::IsInput {
                    path: path.to_owned(),
                    input: input.clone(),
                });
            }
        }
        match std::fs::symlink_metadata(path) {
            Ok(m) if m.is_dir() => Err(OutputError::WrongKind {
                path: path.to_owned(),
                what: "a folder, not a file",
            }),
            Ok(_) if !self.force => Err(OutputError::Exists {
                path: path.to_owned(),
            }),
            _ => Ok(()),
        }
    }

    /// Checks the files `names` that a command writes into the folder `dir` (which
    /// need not exist yet), as [`check_file`](Self::check_file).
    pub fn check_files_in<'a>(
        &mut self,
        dir: &Path,
        names: impl IntoIterator<Item = &'a str>,
    ) -> Result<(), OutputError> {
        if dir.exists() && !dir.is_dir() {
            return Err(OutputError::WrongKind {
                path: dir.to_owned(),
                what: "a file, not a folder",
            });
        }
        for name in names {
            self.check_file(&dir.join(name))?;
        }
        Ok(())
    }

    /// Checks an output folder that is replaced as a whole ([`AtomicFolder`]): it holds
    /// no input; if it exists and is not empty, `--force` is needed and every entry must
    /// be one the command writes (`ours(file name)`), so that nothing else is removed.
    pub fn check_folder(
        &mut self,
        dir: &Path,
        ours: impl Fn(&OsStr) -> bool,
    ) -> Result<(), OutputError> {
        let n = normal(dir);
        if self.claimed.contains(&n) {
            return Err(OutputError::Twice {
                path: dir.to_owned(),
            });
        }
        self.claimed.push(n);
        if let Ok(folder) = std::fs::canonicalize(dir) {
            if let Some((input, ..)) = self.inputs.iter().find(|(_, _, c)| c.starts_with(&folder)) {
                return Err(OutputError::HoldsInput {
                    folder: dir.to_owned(),
                    input: input.clone(),
                });
            }
        }
        let entries = match std::fs::read_dir(dir) {
            Ok(e) => e,
            Err(_) if !dir.exists() => return Ok(()),
            Err(_) if !dir.is_dir() => {
                return Err(OutputError::WrongKind {
                    path: dir.to_owned(),
                    what: "a file, not a folder",
                })
            }
            Err(source) => {
                return Err(OutputError::Io {
                    path: dir.to_owned(),
                    source,
                })
            }
        };
        let mut any = false;
        for entry in entries {
            let entry = entry.map_err(io(dir))?;
            let is_file = entry.file_type().map(|t| t.is_file()).unwrap_or(false);
            if !is_file || !ours(&entry.file_name()) {
                return Err(OutputError::Foreign {
                    folder: dir.to_owned(),
                    entry: entry.path(),
                });
            }
            any = true;
        }
        if any && !self.force {
            return Err(OutputError::Exists {
                path: dir.to_owned(),
            });
        }
        Ok(())
    }
}

/// The folder that holds `path` ("." for a bare name), created if missing.
fn parent_dir(path: &Path) -> Result<PathBuf, OutputError> {
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_owned(),
        _ => PathBuf::from("."),
    };
    std::fs::create_dir_all(&dir).map_err(io(&dir))?;
    Ok(dir)
}

/// A hidden temporary name's prefix for `path`: `.NAME.`.
fn temp_prefix(path: &Path) -> std::ffi::OsString {
    let mut prefix = std::ffi::OsString::from(".");
    prefix.push(path.file_name().unwrap_or(OsStr::new("out")));
    prefix.push(".");
    prefix
}

/// A file being written under a temporary name beside its final one; [`commit`]
/// renames it into place. Dropped without `commit`, the temporary file is removed and
/// the final name is untouched.
///
/// [`commit`]: AtomicFile::commit
#[derive(Debug)]
pub struct AtomicFile {
    path: PathBuf,
    temp: Option<tempfile::NamedTempFile>,
}

impl AtomicFile {
    /// Starts writing `path` (its folder is created if missing).
    pub fn create(path: impl AsRef<Path>) -> Result<AtomicFile, OutputError> {
        let path = path.as_ref();
        if path.file_name().is_none() {
            return Err(OutputError::WrongKind {
                path: path.to_owned(),
                what: "not a file name",
            });
        }
        let dir = parent_dir(path)?;
        let temp = tempfile::Builder::new()
            .prefix(&temp_prefix(path))
            .suffix(".tmp")
            .tempfile_in(&dir)
            .map_err(io(path))?;
        TempFiles::register(temp.path());
        Ok(AtomicFile {
            path: path.to_owned(),
            temp: Some(temp),
        })
    }

    /// The final name.
    pub fn path(&self) -> &Path {
        &self.path
    }

    fn file(&mut self) -> std::io::Result<&mut File> {
        self.temp
            .as_mut()
            .map(|t| t.as_file_mut())
            .ok_or_else(|| std::io::Error::other("the file was already committed"))
    }

    /// Flushes the file to disk and renames it to its final name, replacing what was
    /// there (the caller checked with [`Outputs`] that it may).
    pub fn commit(mut self) -> Result<(), OutputError> {
        let Some(temp) = self.temp.take() else {
            return Ok(());
        };
        let temp_path = temp.path().to_owned();
        let result = temp
            .as_file()
            .sync_all()
            .map_err(io(&self.path))
            .and_then(|()| {
                temp.persist(&self.path)
                    .map(drop)
                    .map_err(|e| OutputError::Io {
                        path: self.path.clone(),
                        source: e.error,
                    })
            });
        // Renamed, or removed by the drop of the failed persist's file.
        TempFiles::unregister(&temp_path);
        result
    }
}

impl Write for AtomicFile {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.file()?.write(buf)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.file()?.flush()
    }
}

impl Seek for AtomicFile {
    fn seek(&mut self, pos: SeekFrom) -> std::io::Result<u64> {
        self.file()?.seek(pos)
    }
}

impl Drop for AtomicFile {
    fn drop(&mut self) {
        if let Some(temp) = self.temp.take() {
            TempFiles::unregister(temp.path());
            // NamedTempFile's drop removes the file.
        }
    }
}

/// Writes `bytes` to `path` through an [`AtomicFile`].
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), OutputError> {
    let mut f = AtomicFile::create(path)?;
    f.write_all(bytes).map_err(io(path))?;
    f.commit()
}

/// A folder being filled under a temporary name beside its final one; [`commit`]
/// puts it in place of the final folder (removing the old folder's files, which
/// [`Outputs::check_folder`] allowed). Dropped without `commit`, the temporary folder
/// and everything in it are removed.
///
/// [`commit`]: AtomicFolder::commit
#[derive(Debug)]
pub struct AtomicFolder {
    path: PathBuf,
    temp: Option<tempfile::TempDir>,
}

impl AtomicFolder {
    /// Starts filling the folder `path`; write into [`temp_path`](Self::temp_path).
    pub fn create(path: impl AsRef<Path>) -> Result<AtomicFolder, OutputError> {
        let path = path.as_ref();
        let dir = parent_dir(path)?;
        let temp = tempfile::Builder::new()
            .prefix(&temp_prefix(path))
            .suffix(".tmp")
            .tempdir_in(&dir)
            .map_err(io(path))?;
        TempFiles::register(temp.path());
        Ok(AtomicFolder {
            path: path.to_owned(),
            temp: Some(temp),
        })
    }

    /// The final name.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Where the files go until [`commit`](Self::commit).
    pub fn temp_path(&self) -> &Path {
        self.temp.as_ref().map_or(&self.path, |t| t.path())
    }

    /// Puts the folder in place: an old folder at the final name is moved aside, the
    /// new one renamed in, and the old one removed.
    pub fn commit(mut self) -> Result<(), OutputError> {
        let Some(temp) = self.temp.take() else {
            return Ok(());
        };
        let temp_path = temp.keep();
        TempFiles::unregister(&temp_path);
        let fail = |e: std::io::Error, path: &Path| {
            let _ = std::fs::remove_dir_all(&temp_path);
            OutputError::Io {
                path: path.to_owned(),
                source: e,
            }
        };
        let old = if self.path.exists() {
            let mut aside = temp_path.clone().into_os_string();
            aside.push(".old");
            let aside = PathBuf::from(aside);
            std::fs::rename(&self.path, &aside).map_err(|e| fail(e, &self.path))?;
            Some(aside)
        } else {
            None
        };
        if let Err(e) = std::fs::rename(&temp_path, &self.path) {
            if let Some(aside) = &old {
                // Put the old folder back: nothing is lost.
                let _ = std::fs::rename(aside, &self.path);
            }
            return Err(fail(e, &self.path));
        }
        if let Some(aside) = old {
            std::fs::remove_dir_all(&aside).map_err(io(&aside))?;
        }
        Ok(())
    }
}

impl Drop for AtomicFolder {
    fn drop(&mut self) {
        if let Some(temp) = self.temp.take() {
            TempFiles::unregister(temp.path());
            // TempDir's drop removes the folder and its files.
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dir(name: &str) -> tempfile::TempDir {
        tempfile::Builder::new()
            .prefix(&format!("zfocus-outfile-{name}-"))
            .tempdir()
            .unwrap()
    }

    fn names(d: &Path) -> Vec<String> {
        let mut v: Vec<String> = std::fs::read_dir(d)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    }

    #[test]
    fn an_existing_output_needs_force_and_an_input_is_never_replaced() {
        let d = dir("policy");
        let input = d.path().join("in.tif");
        std::fs::write(&input, b"stack").unwrap();
        let out = d.path().join("out.csv");
        std::fs::write(&out, b"old").unwrap();
        let plain = || Outputs::new(false).input(&input);
        let e = plain().check_file(&out).unwrap_err();
        assert_eq!(
            e.to_string(),
            format!(
                "{} already exists: pass --force to replace it, or choose another name",
                out.display()
            )
        );
        assert!(Outputs::new(true).input(&input).check_file(&out).is_ok());
        let mut two = plain();
        assert!(two.check_file(&d.path().join("new.csv")).is_ok());
        assert!(matches!(
            two.check_file(&d.path().join(".").join("new.csv")),
            Err(OutputError::Twice { .. })
        ));
        // The input, by another name too.
        let forced = || Outputs::new(true).input(&input);
        let via = d.path().join(".").join("in.tif");
        assert!(matches!(
            forced().check_file(&via),
            Err(OutputError::IsInput { .. })
        ));
        #[cfg(unix)]
        {
            let link = d.path().join("link.tif");
            std::os::unix::fs::symlink(&input, &link).unwrap();
            assert!(matches!(
                forced().check_file(&link),
                Err(OutputError::IsInput { .. })
            ));
        }
        assert_eq!(std::fs::read(&input).unwrap(), b"stack");
    }

    #[test]
    fn an_atomic_file_appears_only_when_committed() {
        let d = dir("file");
        let out = d.path().join("sub").join("a.txt");
        let mut f = AtomicFile::create(&out).unwrap();
        f.write_all(b"hello").unwrap();
        assert!(!out.exists());
        assert_eq!(names(&d.path().join("sub")).len(), 1);
        f.commit().unwrap();
        assert_eq!(std::fs::read(&out).unwrap(), b"hello");
        assert_eq!(names(&d.path().join("sub")), vec!["a.txt"]);
        // An abandoned write leaves the old file and no temporary one.
        let mut f = AtomicFile::create(&out).unwrap();
        f.write_all(b"half").unwrap();
        drop(f);
        assert_eq!(std::fs::read(&out).unwrap(), b"hello");
        assert_eq!(names(&d.path().join("sub")), vec!["a.txt"]);
    }

    #[test]
    fn a_folder_is_swapped_whole_and_foreign_files_stop_it() {
        let d = dir("folder");
        let out = d.path().join("data");
        std::fs::create_dir(&out).unwrap();
        std::fs::write(out.join("c0_0.png"), b"old").unwrap();
        std::fs::write(out.join("c0_9.png"), b"stale").unwrap();
        let ours = |n: &OsStr| n.to_string_lossy().ends_with(".png");
        assert!(matches!(
            Outputs::new(false).check_folder(&out, ours),
            Err(OutputError::Exists { .. })
        ));
        Outputs::new(true).check_folder(&out, ours).unwrap();
        let f = AtomicFolder::create(&out).unwrap();
        std::fs::write(f.temp_path().join("c0_0.png"), b"new").unwrap();
        f.commit().unwrap();
        assert_eq!(names(&out), vec!["c0_0.png"]);
        assert_eq!(std::fs::read(out.join("c0_0.png")).unwrap(), b"new");
        assert_eq!(names(d.path()), vec!["data"]);
        std::fs::write(out.join("notes.txt"), b"mine").unwrap();
        let e = Outputs::new(true).check_folder(&out, ours).unwrap_err();
        assert!(matches!(e, OutputError::Foreign { .. }), "{e}");
        // An input inside the folder.
        let e = Outputs::new(true)
            .input(&out.join("notes.txt"))
            .check_folder(&out, |_| true)
            .unwrap_err();
        assert!(matches!(e, OutputError::HoldsInput { .. }), "{e}");
    }
}
