//! What the host's tests share: running the `zfocus` binary, reading the one JSON object
//! `--json` prints, scratch folders that clean up after themselves, and the platforms'
//! GPR models, each calibrated once for the whole test binary.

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

/// The GPR model of `scene` (platform-a or platform-b) that autofocus calibrates on the
/// rig (a 301-frame sweep of +-3 um around focus at 50 um, seed 1000, nine features),
/// made once per scene for the whole test binary.
pub fn platform_model(scene: &str) -> &'static zfocus::depth::DepthModel {
    use std::sync::OnceLock;
    use zfocus::autofocus::calibration::{calibrate_sweep, SweepOptions};
    use zfocus::depth::DepthModel;
    use zfocus::sim::rig::{RigCamera, RigCameraConfig};
    use zfocus::sim::{Scene, SimConfig, SimSession};

    static A: OnceLock<DepthModel> = OnceLock::new();
    static B: OnceLock<DepthModel> = OnceLock::new();
    let cell = match scene {
        "platform-a" => &A,
        "platform-b" => &B,
        other => panic!("no shared model for {other}"),
    };
    cell.get_or_init(|| {
        let sim = SimSession::spawn(SimConfig {
            seed: 1000,
            ..SimConfig::stepped()
        })
        .expect("rig");
        let mut stage = sim.stage().expect("stage");
        let mut camera = RigCamera::new(
            sim.rig(),
            Scene::by_name(scene).expect("scene"),
            RigCameraConfig {
                focus_um: 50.0,
                fps: 50.0,
                seed: 1000,
            },
        )
        .expect("camera");
        calibrate_sweep(
            &mut stage,
            &mut camera,
            zfocus::Axis::Piezo,
            &SweepOptions {
                focus_um: 50.0,
                half_range_um: 3.0,
                step_um: 0.02,
                scene: Some(scene.into()),
            },
        )
        .expect("calibration")
    })
}
