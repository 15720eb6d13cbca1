//! Ctrl-C and SIGTERM, handled so that nothing is left moving or half-written.
//!
//! [`install`] (called once by the command line) starts a thread that waits for
//! SIGINT and SIGTERM. On the first signal it
//! - removes every temporary file registered with [`TempFiles`] (outputs are written
//!   to a temporary name and renamed when complete, so that an interrupted run leaves
//!   nothing behind);
//! - exits at once with 128 + the signal's number, unless a [`Critical`] section is
//!   open: then it only records the signal, and the code in the section sees
//!   [`requested`] and winds down itself (a command that started motion sends its
//!   stop, waits for the acknowledgement, then exits with [`exit_code`]).
//!
//! A second signal while a critical section is open exits at once (after removing
//! temporary files): the user asked twice. The controller's watchdog then stops the
//! axes when the link falls silent.
//!
//! Without [`install`] (library use, tests) nothing is registered and [`requested`]
//! is always `None`.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicI32, AtomicUsize, Ordering};
use std::sync::Mutex;

/// The signal received, 0 while none has been.
static SIGNAL: AtomicI32 = AtomicI32::new(0);
/// Open critical sections.
static CRITICAL: AtomicUsize = AtomicUsize::new(0);
/// Temporary files to remove when a signal ends the process.
static TEMP_FILES: Mutex<BTreeSet<PathBuf>> = Mutex::new(BTreeSet::new());

/// SIGINT's number (Ctrl-C).
pub const SIGINT: i32 = signal_hook::consts::SIGINT;
/// SIGTERM's number (`kill PID`).
pub const SIGTERM: i32 = signal_hook::consts::SIGTERM;

/// Starts the signal thread. Idempotent in effect; call it once, early, from `main`.
/// Returns an error only if the signal handlers cannot be registered.
pub fn install() -> std::io::Result<()> {
    let mut signals = signal_hook::iterator::Signals::new([SIGINT, SIGTERM])?;
    std::thread::Builder::new()
        .name("zfocus-signals".into())
        .spawn(move || {
            for signal in signals.forever() {
                let first = SIGNAL
                    .compare_exchange(0, signal, Ordering::SeqCst, Ordering::SeqCst)
                    .is_ok();
                remove_temp_files();
                if !first || CRITICAL.load(Ordering::SeqCst) == 0 {
                    std::process::exit(128 + signal);
                }
            }
        })?;
    Ok(())
}

/// The signal that asked this process to stop, if one did.
pub fn requested() -> Option<i32> {
    match SIGNAL.load(Ordering::SeqCst) {
        0 => None,
        s => Some(s),
    }
}

/// The exit code for `signal` (the shell's convention: 128 + its number).
pub fn exit_code(signal: i32) -> u8 {
    u8::try_from(128 + signal).unwrap_or(1)
}

/// The signal's name for messages.
pub fn signal_name(signal: i32) -> &'static str {
    match signal {
        SIGINT => "SIGINT (Ctrl-C)",
        SIGTERM => "SIGTERM",
        _ => "a signal",
    }
}

/// Records `signal` as if it had been received (for tests of the wind-down paths).
#[doc(hidden)]
pub fn simulate(signal: i32) {
    SIGNAL.store(signal, Ordering::SeqCst);
}

/// Forgets a simulated signal (tests only).
#[doc(hidden)]
pub fn reset() {
    SIGNAL.store(0, Ordering::SeqCst);
}

/// While alive, a signal does not end the process: the holder polls [`requested`]
/// and winds down (stops the motion it started) itself.
#[derive(Debug)]
#[must_use = "the section ends when the guard is dropped"]
pub struct Critical(());

impl Critical {
    /// Opens a critical section.
    pub fn enter() -> Critical {
        CRITICAL.fetch_add(1, Ordering::SeqCst);
        Critical(())
    }
}

impl Drop for Critical {
    fn drop(&mut self) {
        CRITICAL.fetch_sub(1, Ordering::SeqCst);
    }
}

/// The registry of temporary files that a signal must not leave behind.
pub struct TempFiles;

impl TempFiles {
    /// Registers `path` (a file, or a folder with its files): it is removed if a signal
    /// ends the process.
    pub fn register(path: &Path) {
        if let Ok(mut set) = TEMP_FILES.lock() {
            set.insert(path.to_path_buf());
        }
    }

    /// Forgets `path` (it was renamed to its final name, or removed).
    pub fn unregister(path: &Path) {
        if let Ok(mut set) = TEMP_FILES.lock() {
            set.remove(path);
        }
    }
}

fn remove_temp_files() {
    // A poisoned lock still holds the paths.
    let set = match TEMP_FILES.lock() {
        Ok(set) => set,
        Err(poisoned) => poisoned.into_inner(),
    };
    for path in set.iter() {
        // A temporary output folder (`zfocus::outfile::AtomicFolder`) goes with its files.
        if std::fs::remove_file(path).is_err() {
            let _ = std::fs::remove_dir_all(path);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exit_codes_follow_the_shell() {
        assert_eq!(exit_code(SIGINT), 130);
        assert_eq!(exit_code(SIGTERM), 143);
    }

    #[test]
    fn registered_temp_files_are_removed() {
        let dir = std::env::temp_dir().join(format!("zfocus-int-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let keep = dir.join("keep");
        let temp = dir.join("temp");
        std::fs::write(&keep, b"k").unwrap();
        std::fs::write(&temp, b"t").unwrap();
        TempFiles::register(&temp);
        remove_temp_files();
        TempFiles::unregister(&temp);
        assert!(keep.exists());
        assert!(!temp.exists());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
