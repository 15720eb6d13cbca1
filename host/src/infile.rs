//! Input files taken safely: only regular files are opened (a fifo or a device would
//! block a read for ever, or never end), and nothing is read or allocated beyond
//! [`MEMORY_BUDGET_BYTES`].
//!
//! This module owns the checks made before an input is opened. It must not parse.

use std::path::{Path, PathBuf};

/// The most memory one input may make zfocus allocate, bytes (768 MiB): the frames a
/// command holds at once, a model's matrices. With the program itself this keeps the
/// peak under 1 GiB for any input; an input that would need more is refused before
/// anything is allocated, with a message that says by how much.
pub const MEMORY_BUDGET_BYTES: u64 = 768 * 1024 * 1024;

/// Largest text file (a model, a model set, a CSV) read whole, bytes (64 MiB). A
/// calibration of the largest size zfocus loads is about 2 MB of JSON.
pub const MAX_TEXT_FILE_BYTES: u64 = 64 * 1024 * 1024;

/// Why an input file is not opened.
#[derive(Debug, thiserror::Error)]
pub enum InputError {
    /// It does not exist or cannot be examined.
    #[error("cannot read {}: {source}", path.display())]
    Unreadable {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// It is not a regular file (nor a folder where one is allowed).
    #[error("{} is {kind}, not a regular file: zfocus reads only files (and folders of images); copy the data to a file first", path.display())]
    NotAFile {
        /// The path.
        path: PathBuf,
        /// What it is, e.g. "a fifo (named pipe)".
        kind: &'static str,
    },
    /// It is larger than zfocus reads.
    #[error("{} is {size} bytes; at most {limit} bytes are read ({what})", path.display())]
    TooLarge {
        /// The file.
        path: PathBuf,
        /// Its size, bytes.
        size: u64,
        /// The limit, bytes.
        limit: u64,
        /// Which limit.
        what: &'static str,
    },
}

/// What a path that is neither a file nor a folder is, for messages.
fn kind_of(t: std::fs::FileType) -> &'static str {
    #[cfg(unix)]
    {
        use std::os::unix::fs::FileTypeExt as _;
        if t.is_fifo() {
            return "a fifo (named pipe)";
        }
        if t.is_char_device() {
            return "a character device";
        }
        if t.is_block_device() {
            return "a block device";
        }
        if t.is_socket() {
            return "a socket";
        }
    }
    if t.is_dir() {
        "a folder"
    } else {
        "not a regular file"
    }
}

/// Checks, without opening it, that `path` is a regular file (symbolic links followed);
/// returns its size in bytes.
pub fn regular_file(path: &Path) -> Result<u64, InputError> {
    let m = std::fs::metadata(path).map_err(|source| InputError::Unreadable {
        path: path.to_owned(),
        source,
    })?;
    if !m.is_file() {
        return Err(InputError::NotAFile {
            path: path.to_owned(),
            kind: kind_of(m.file_type()),
        });
    }
    Ok(m.len())
}

/// Checks that `path` is a regular file or a folder; returns whether it is a folder.
pub fn file_or_folder(path: &Path) -> Result<bool, InputError> {
    match std::fs::metadata(path) {
        Ok(m) if m.is_dir() => Ok(true),
        _ => regular_file(path).map(|_| false),
    }
}

/// Reads the regular file `path` whole, refusing one over [`MAX_TEXT_FILE_BYTES`].
pub fn read_bounded(path: &Path) -> Result<Vec<u8>, InputError> {
    let size = regular_file(path)?;
    if size > MAX_TEXT_FILE_BYTES {
        return Err(InputError::TooLarge {
            path: path.to_owned(),
            size,
            limit: MAX_TEXT_FILE_BYTES,
            what: "zfocus::infile::MAX_TEXT_FILE_BYTES",
        });
    }
    std::fs::read(path).map_err(|source| InputError::Unreadable {
        path: path.to_owned(),
        source,
    })
}

/// [`read_bounded`] as UTF-8 text; a file that is not UTF-8 is `InvalidData`.
pub fn read_text(path: &Path) -> Result<String, InputError> {
    let bytes = read_bounded(path)?;
    String::from_utf8(bytes).map_err(|_| InputError::Unreadable {
        path: path.to_owned(),
        source: std::io::Error::new(std::io::ErrorKind::InvalidData, "not a UTF-8 text file"),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn folders_devices_and_files_are_told_apart() {
        let d = tempfile::tempdir().unwrap();
        let f = d.path().join("a.json");
        std::fs::write(&f, b"{}").unwrap();
        assert_eq!(regular_file(&f).unwrap(), 2);
        assert_eq!(read_text(&f).unwrap(), "{}");
        assert!(file_or_folder(d.path()).unwrap());
        let e = regular_file(d.path()).unwrap_err();
        assert!(
            e.to_string().contains("is a folder, not a regular file"),
            "{e}"
        );
        #[cfg(unix)]
        {
            let e = regular_file(Path::new("/dev/null")).unwrap_err();
            assert_eq!(
                e.to_string(),
                "/dev/null is a character device, not a regular file: zfocus reads only files \
                 (and folders of images); copy the data to a file first"
            );
        }
        assert!(matches!(
            regular_file(&d.path().join("missing")),
            Err(InputError::Unreadable { .. })
        ));
    }
}
