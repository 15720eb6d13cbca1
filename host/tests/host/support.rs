//! What the command-line tests share: running the `zfocus` binary and reading the one
//! JSON object `--json` prints.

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
