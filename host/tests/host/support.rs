//! What the host's tests share: running the `zfocus` binary, reading the one JSON object
//! `--json` prints, and scratch folders that clean up after themselves.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use serde_json::Value;

/// Runs the `zfocus` binary built for these tests with `args`.
pub fn zfocus(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_zfocus"))
        .args(args)
        .output()
        .expect("run zfocus")
}

/// stdout, as text.
pub fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// stderr, as text.
pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// stdout must be exactly one line holding one JSON object.
pub fn one_json_object(o: &Output) -> Value {
    let text = stdout(o);
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), 1, "stdout {text:?}, stderr {}", stderr(o));
    let v: Value = serde_json::from_str(lines[0]).expect("valid JSON");
    assert!(v.is_object(), "{v}");
    v
}

/// A fresh, empty folder for one test, `zfocus-NAME-PID` in the temp dir, removed with
/// everything in it when the test ends: also when it fails, since the guard is dropped
/// while the panic unwinds.
pub struct Scratch(PathBuf);

impl Scratch {
    /// Creates the folder (emptied first if a crashed run left it).
    pub fn new(name: &str) -> Scratch {
        let dir = std::env::temp_dir().join(format!("zfocus-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("scratch folder");
        Scratch(dir)
    }

    /// `name` inside the folder, as the text a command line takes.
    pub fn path(&self, name: &str) -> String {
        self.0.join(name).display().to_string()
    }
}

impl std::ops::Deref for Scratch {
    type Target = Path;
    fn deref(&self) -> &Path {
        &self.0
    }
}

impl AsRef<Path> for Scratch {
    fn as_ref(&self) -> &Path {
        &self.0
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}
