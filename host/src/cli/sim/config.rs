//! Validation of `zfocus sim` arguments into a [`SimJob`], before any frame is
//! rendered or any file is created. Every error names the flag and the fix.

use std::path::{Path, PathBuf};

use zfocus::frames::Pose;
use zfocus::sim::{BitDepth, Scene, MAX_DEFOCUS_UM};

use super::args::{
    CameraArgs, DatasetArgs, FrameArgs, PoseArgs, SheetArgs, SimAction, SimArgs, StackArgs,
    TrajectoryArg, VideoArgs,
};

/// Most frames (or images) one command writes: a guard against a typo such as
/// `--step-um 0.00001` filling the disk.
pub const MAX_FRAMES: usize = 100_000;

/// The camera side of every rendering command.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraSetup {
    /// The scene, by name (checked against the catalogue by clap).
    pub scene: &'static str,
    /// Noise (and random pose) seed.
    pub seed: u64,
    /// ADC bits.
    pub bit_depth: BitDepth,
}

/// The object's motion in a video.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Motion {
    /// Still at the centre.
    Static,
    /// Sine about the centre.
    Sine,
    /// Triangle about the centre.
    Triangle,
    /// Random walk within the amplitude, `rms_step_um` per frame.
    RandomWalk {
        /// RMS step per frame, um.
        rms_step_um: f64,
    },
}

/// A validated `zfocus sim` command.
#[derive(Debug, Clone, PartialEq)]
pub enum SimCommand {
    /// A through-focus stack.
    Stack {
        /// Camera.
        camera: CameraSetup,
        /// Pose (robots).
        pose: Option<Pose>,
        /// Stage positions, um, in order.
        z_um: Vec<f64>,
        /// Step, um (for ImageJ's spacing).
        step_um: f64,
        /// Frame rate.
        fps: f64,
        /// The TIFF.
        out: PathBuf,
        /// The CSV beside it.
        csv: PathBuf,
    },
    /// A video.
    Video {
        /// Camera.
        camera: CameraSetup,
        /// Pose (robots).
        pose: Option<Pose>,
        /// How the object moves.
        motion: Motion,
        /// Centre, um.
        center_um: f64,
        /// Amplitude, um.
        amplitude_um: f64,
        /// Period, s.
        period_s: f64,
        /// Stage position, um.
        stage_z_um: f64,
        /// Frame rate.
        fps: f64,
        /// Frames.
        frames: usize,
        /// The TIFF.
        out: PathBuf,
        /// The CSV beside it.
        csv: PathBuf,
    },
    /// A data set.
    Dataset {
        /// Camera.
        camera: CameraSetup,
        /// Class centres, um.
        centers_um: Vec<f64>,
        /// Class width, um.
        spacing_um: f64,
        /// Images per class.
        per_class: usize,
        /// Largest random pitch / roll (robots), degrees.
        max_tilt_deg: f64,
        /// Width of the defocus interval around each centre, um (0: at the centre).
        depth_jitter_um: f64,
        /// Pitch / roll grid step (robots), degrees; `None`: uniform.
        pose_step_deg: Option<f64>,
        /// Walk the pitch-roll grid's cells in turn rather than drawing them.
        pose_cycle: bool,
        /// Fixed yaw (robots), degrees; `None`: uniform in [0, 360).
        yaw_deg: Option<f64>,
        /// The folder.
        out: PathBuf,
    },
    /// One frame.
    Frame {
        /// Camera.
        camera: CameraSetup,
        /// Pose (robots).
        pose: Option<Pose>,
        /// Defocus, um.
        defocus_um: f64,
        /// The image.
        out: PathBuf,
        /// TIFF rather than PNG.
        tiff: bool,
    },
    /// Contact sheets.
    Sheet {
        /// Scenes, in order.
        scenes: Vec<&'static str>,
        /// Frames per strip.
        frames: usize,
        /// Tile width, px.
        tile_px: u32,
        /// Seed.
        seed: u64,
        /// The folder.
        out: PathBuf,
    },
}

/// Everything `zfocus sim` needs to run.
#[derive(Debug, Clone, PartialEq)]
pub struct SimJob {
    /// One JSON object on stdout instead of text.
    pub json: bool,
    /// Outputs that exist may be replaced.
    pub force: bool,
    /// What to do.
    pub command: SimCommand,
}

/// A `zfocus sim` command line that parses but does not make sense.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SimJobError {
    /// A climb of hundreds of um is for the focus lock to follow, not a stack to render.
    #[error("--trajectory ramp is for `zfocus track --lock` (a climb the lock follows with the manipulator's help); `zfocus sim` renders static, sine, triangle and random-walk motion")]
    RampIsForTrack,
    /// NaN or infinite.
    #[error("{flag} must be a finite number, got {value}")]
    NotFinite {
        /// The flag.
        flag: &'static str,
        /// The value.
        value: f64,
    },
    /// Zero or negative.
    #[error("{flag} must be above zero, got {value}")]
    NotPositive {
        /// The flag.
        flag: &'static str,
        /// The value.
        value: f64,
    },
    /// Outside its range.
    #[error("{flag} = {value} is out of range: it must be {expected}")]
    OutOfRange {
        /// The flag.
        flag: &'static str,
        /// The value.
        value: f64,
        /// The range, in words.
        expected: &'static str,
    },
    /// A range whose start is not below its end.
    #[error("{from_flag} ({from}) must be below {to_flag} ({to})")]
    EmptyRange {
        /// The start's flag.
        from_flag: &'static str,
        /// The start.
        from: f64,
        /// The end's flag.
        to_flag: &'static str,
        /// The end.
        to: f64,
    },
    /// More frames than [`MAX_FRAMES`].
    #[error("that is {count} frames, more than the {MAX_FRAMES} one command writes: {fix}")]
    TooManyFrames {
        /// Frames asked for.
        count: f64,
        /// What to change.
        fix: &'static str,
    },
    /// The dataset's range is not a whole number of class spacings.
    #[error(
        "--to-um - --from-um ({span}) must be a whole number of --spacing-um ({spacing}): class \
         centres are --from-um, --from-um + --spacing-um, ..., --to-um"
    )]
    NotAGrid {
        /// `to - from`.
        span: f64,
        /// The spacing.
        spacing: f64,
    },
    /// Unsupported bit depth.
    #[error("--bit-depth {0} is not supported: use 8, 12 or 16")]
    BitDepth(u32),
    /// A pose for a scene without one.
    #[error("{flag}: scene `{scene}` has no pose; only robot-a and robot-b take --pitch-deg, --roll-deg and --yaw-deg")]
    NoPose {
        /// The flag.
        flag: &'static str,
        /// The scene.
        scene: &'static str,
    },
    /// A file output with the wrong extension.
    #[error("--out {}: {expected}", path.display())]
    OutExtension {
        /// The path.
        path: PathBuf,
        /// What it must end in.
        expected: &'static str,
    },
    /// An output that cannot be a file or folder of ours.
    #[error("--out {}: {problem}", path.display())]
    OutPath {
        /// The path.
        path: PathBuf,
        /// What is wrong.
        problem: String,
    },
}

/// Checks parsed arguments and turns them into a [`SimJob`].
pub fn validate(args: SimArgs) -> Result<SimJob, SimJobError> {
    let command = match args.action {
        SimAction::Stack(a) => stack(a)?,
        SimAction::Video(a) => video(a)?,
        SimAction::Dataset(a) => dataset(a)?,
        SimAction::Frame(a) => frame(a)?,
        SimAction::Sheet(a) => sheet(a)?,
    };
    Ok(SimJob {
        json: args.json,
        force: args.force,
        command,
    })
}

fn stack(a: StackArgs) -> Result<SimCommand, SimJobError> {
    let camera = camera(&a.camera)?;
    let pose = pose(&a.pose, camera.scene)?;
    finite("--z-from-um", a.z_from_um)?;
    finite("--z-to-um", a.z_to_um)?;
    positive("--step-um", a.step_um)?;
    positive("--fps", a.fps)?;
    range("--z-from-um", a.z_from_um, "--z-to-um", a.z_to_um)?;
    for (flag, z) in [("--z-from-um", a.z_from_um), ("--z-to-um", a.z_to_um)] {
        defocus_in_range(flag, z)?;
    }
    // Both ends included; a hair of tolerance so that -3..3 by 0.01 is 601 frames.
    let steps = ((a.z_to_um - a.z_from_um) / a.step_um + 1e-9).floor();
    if steps + 1.0 > MAX_FRAMES as f64 {
        return Err(SimJobError::TooManyFrames {
            count: steps + 1.0,
            fix: "use a larger --step-um or a shorter range",
        });
    }
    // Rounded to 1e-9 um (a femtometre, far below any stage's resolution) so that the
    // CSV reads 0.3 rather than 0.30000000000000004.
    let z_um = (0..=steps as usize)
        .map(|i| ((a.z_from_um + i as f64 * a.step_um) * 1e9).round() / 1e9)
        .collect();
    let out = tiff_out(&a.out)?;
    let csv = out.with_extension("csv");
    Ok(SimCommand::Stack {
        camera,
        pose,
        z_um,
        step_um: a.step_um,
        fps: a.fps,
        out,
        csv,
    })
}

fn video(a: VideoArgs) -> Result<SimCommand, SimJobError> {
    let camera = camera(&a.camera)?;
    let pose = pose(&a.pose, camera.scene)?;
    finite("--center-um", a.center_um)?;
    finite("--amplitude-um", a.amplitude_um)?;
    finite("--stage-z-um", a.stage_z_um)?;
    positive("--period-s", a.period_s)?;
    positive("--fps", a.fps)?;
    positive("--duration-s", a.duration_s)?;
    if a.amplitude_um < 0.0 {
        return Err(SimJobError::OutOfRange {
            flag: "--amplitude-um",
            value: a.amplitude_um,
            expected: ">= 0 um",
        });
    }
    let motion = match a.trajectory {
        TrajectoryArg::Ramp => return Err(SimJobError::RampIsForTrack),
        TrajectoryArg::Static => Motion::Static,
        TrajectoryArg::Sine => Motion::Sine,
        TrajectoryArg::Triangle => Motion::Triangle,
        TrajectoryArg::RandomWalk => {
            finite("--rms-step-um", a.rms_step_um)?;
            if a.rms_step_um < 0.0 {
                return Err(SimJobError::OutOfRange {
                    flag: "--rms-step-um",
                    value: a.rms_step_um,
                    expected: ">= 0 um",
                });
            }
            if a.amplitude_um <= 0.0 {
                return Err(SimJobError::NotPositive {
                    flag: "--amplitude-um",
                    value: a.amplitude_um,
                });
            }
            Motion::RandomWalk {
                rms_step_um: a.rms_step_um,
            }
        }
    };
    let reach = a.center_um.abs() + a.amplitude_um + a.stage_z_um.abs();
    if reach > MAX_DEFOCUS_UM {
        return Err(SimJobError::OutOfRange {
            flag: "--amplitude-um",
            value: a.amplitude_um,
            expected: "such that |center| + amplitude + |stage z| <= 10000 um",
        });
    }
    let count = (a.duration_s * a.fps).round();
    if count > MAX_FRAMES as f64 {
        return Err(SimJobError::TooManyFrames {
            count,
            fix: "use a shorter --duration-s or a lower --fps",
        });
    }
    let frames = (count as usize).max(1);
    let out = tiff_out(&a.out)?;
    let csv = out.with_extension("csv");
    Ok(SimCommand::Video {
        camera,
        pose,
        motion,
        center_um: a.center_um,
        amplitude_um: a.amplitude_um,
        period_s: a.period_s,
        stage_z_um: a.stage_z_um,
        fps: a.fps,
        frames,
        out,
        csv,
    })
}

fn dataset(a: DatasetArgs) -> Result<SimCommand, SimJobError> {
    let camera = camera(&a.camera)?;
    finite("--from-um", a.from_um)?;
    finite("--to-um", a.to_um)?;
    positive("--spacing-um", a.spacing_um)?;
    range("--from-um", a.from_um, "--to-um", a.to_um)?;
    let span = a.to_um - a.from_um;
    let intervals = (span / a.spacing_um).round();
    if (intervals * a.spacing_um - span).abs() > 1e-6 * a.spacing_um.max(span) {
        return Err(SimJobError::NotAGrid {
            span,
            spacing: a.spacing_um,
        });
    }
    for (flag, c) in [("--from-um", a.from_um), ("--to-um", a.to_um)] {
        let edge = c.abs() + a.spacing_um / 2.0;
        if edge > MAX_DEFOCUS_UM {
            return Err(SimJobError::OutOfRange {
                flag,
                value: c,
                expected: "such that |centre| + spacing / 2 <= 10000 um",
            });
        }
    }
    if a.per_class == 0 {
        return Err(SimJobError::NotPositive {
            flag: "--per-class",
            value: 0.0,
        });
    }
    let classes = intervals + 1.0;
    if classes * a.per_class as f64 > MAX_FRAMES as f64 {
        return Err(SimJobError::TooManyFrames {
            count: classes * a.per_class as f64,
            fix: "use fewer --per-class or fewer classes",
        });
    }
    let takes_pose = scene_takes_pose(camera.scene);
    if takes_pose && !(a.max_tilt_deg.is_finite() && (0.0..=90.0).contains(&a.max_tilt_deg)) {
        return Err(SimJobError::OutOfRange {
            flag: "--max-tilt-deg",
            value: a.max_tilt_deg,
            expected: "in [0, 90] degrees",
        });
    }
    let depth_jitter_um = a.depth_jitter_um.unwrap_or(a.spacing_um);
    if !(depth_jitter_um.is_finite() && (0.0..=a.spacing_um).contains(&depth_jitter_um)) {
        return Err(SimJobError::OutOfRange {
            flag: "--depth-jitter-um",
            value: depth_jitter_um,
            expected: "in [0, --spacing-um] um",
        });
    }
    for (flag, v) in [
        ("--pose-step-deg", a.pose_step_deg),
        ("--yaw-deg", a.yaw_deg),
    ] {
        if v.is_some() && !takes_pose {
            return Err(SimJobError::NoPose {
                flag,
                scene: camera.scene,
            });
        }
        if let Some(v) = v {
            finite(flag, v)?;
        }
    }
    if let Some(step) = a.pose_step_deg {
        let steps = a.max_tilt_deg / step;
        if !(step > 0.0 && (steps - steps.round()).abs() < 1e-9) {
            return Err(SimJobError::OutOfRange {
                flag: "--pose-step-deg",
                value: step,
                expected: "above 0 and dividing --max-tilt-deg into whole steps",
            });
        }
    }
    let centers_um = (0..classes as usize)
        .map(|k| a.from_um + k as f64 * a.spacing_um)
        .collect();
    let out = dir_out(&a.out)?;
    Ok(SimCommand::Dataset {
        camera,
        centers_um,
        spacing_um: a.spacing_um,
        per_class: a.per_class,
        max_tilt_deg: a.max_tilt_deg,
        depth_jitter_um,
        pose_step_deg: a.pose_step_deg,
        pose_cycle: a.pose_cycle,
        yaw_deg: a.yaw_deg,
        out,
    })
}

fn frame(a: FrameArgs) -> Result<SimCommand, SimJobError> {
    let camera = camera(&a.camera)?;
    let pose = pose(&a.pose, camera.scene)?;
    finite("--defocus-um", a.defocus_um)?;
    defocus_in_range("--defocus-um", a.defocus_um)?;
    let tiff = match extension(&a.out).as_deref() {
        Some("png") => false,
        Some("tif" | "tiff") => true,
        _ => {
            return Err(SimJobError::OutExtension {
                path: a.out,
                expected: "the image must end in .png, .tif or .tiff",
            })
        }
    };
    let out = file_out(&a.out)?;
    Ok(SimCommand::Frame {
        camera,
        pose,
        defocus_um: a.defocus_um,
        out,
        tiff,
    })
}

fn sheet(a: SheetArgs) -> Result<SimCommand, SimJobError> {
    let scenes = if a.scenes.is_empty() {
        Scene::NAMES.to_vec()
    } else {
        a.scenes.iter().map(|s| scene_name(s)).collect()
    };
    if a.frames < 2 || a.frames > 64 {
        return Err(SimJobError::OutOfRange {
            flag: "--frames",
            value: a.frames as f64,
            expected: "2 to 64 frames per strip",
        });
    }
    if !(16..=1024).contains(&a.tile_px) {
        return Err(SimJobError::OutOfRange {
            flag: "--tile-px",
            value: f64::from(a.tile_px),
            expected: "16 to 1024 px",
        });
    }
    let out = dir_out(&a.out)?;
    Ok(SimCommand::Sheet {
        scenes,
        frames: a.frames,
        tile_px: a.tile_px,
        seed: a.seed,
        out,
    })
}

/// The catalogue's `'static` name for a name clap already checked.
fn scene_name(name: &str) -> &'static str {
    Scene::NAMES
        .iter()
        .copied()
        .find(|n| *n == name)
        // clap's PossibleValuesParser admits only catalogue names; this is a backstop.
        .unwrap_or(Scene::NAMES[0])
}

fn scene_takes_pose(name: &str) -> bool {
    Scene::by_name(name).is_ok_and(|s| s.takes_pose())
}

fn camera(a: &CameraArgs) -> Result<CameraSetup, SimJobError> {
    let bit_depth =
        BitDepth::from_bits(a.bit_depth).map_err(|_| SimJobError::BitDepth(a.bit_depth))?;
    Ok(CameraSetup {
        scene: scene_name(&a.scene),
        seed: a.seed,
        bit_depth,
    })
}

fn pose(a: &PoseArgs, scene: &'static str) -> Result<Option<Pose>, SimJobError> {
    let given = [
        ("--pitch-deg", a.pitch_deg),
        ("--roll-deg", a.roll_deg),
        ("--yaw-deg", a.yaw_deg),
    ];
    if !scene_takes_pose(scene) {
        if let Some((flag, _)) = given.iter().find(|(_, v)| v.is_some()) {
            return Err(SimJobError::NoPose { flag, scene });
        }
        return Ok(None);
    }
    for (flag, v) in given {
        let Some(v) = v else { continue };
        finite(flag, v)?;
        if flag != "--yaw-deg" && v.abs() > 90.0 {
            return Err(SimJobError::OutOfRange {
                flag,
                value: v,
                expected: "in [-90, 90] degrees",
            });
        }
    }
    Ok(Some(Pose {
        pitch_deg: a.pitch_deg.unwrap_or(0.0),
        roll_deg: a.roll_deg.unwrap_or(0.0),
        yaw_deg: a.yaw_deg.unwrap_or(0.0),
    }))
}

fn finite(flag: &'static str, value: f64) -> Result<(), SimJobError> {
    if value.is_finite() {
        Ok(())
    } else {
        Err(SimJobError::NotFinite { flag, value })
    }
}

fn positive(flag: &'static str, value: f64) -> Result<(), SimJobError> {
    finite(flag, value)?;
    if value > 0.0 {
        Ok(())
    } else {
        Err(SimJobError::NotPositive { flag, value })
    }
}

fn range(
    from_flag: &'static str,
    from: f64,
    to_flag: &'static str,
    to: f64,
) -> Result<(), SimJobError> {
    if from < to {
        Ok(())
    } else {
        Err(SimJobError::EmptyRange {
            from_flag,
            from,
            to_flag,
            to,
        })
    }
}

fn defocus_in_range(flag: &'static str, value: f64) -> Result<(), SimJobError> {
    if value.abs() <= MAX_DEFOCUS_UM {
        Ok(())
    } else {
        Err(SimJobError::OutOfRange {
            flag,
            value,
            expected: "within +-10000 um",
        })
    }
}

fn extension(path: &Path) -> Option<String> {
    path.extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase)
}

fn tiff_out(path: &Path) -> Result<PathBuf, SimJobError> {
    match extension(path).as_deref() {
        Some("tif" | "tiff") => file_out(path),
        _ => Err(SimJobError::OutExtension {
            path: path.to_owned(),
            expected: "a stack is a multi-page TIFF: the name must end in .tif or .tiff",
        }),
    }
}

/// A file we may create: not a folder, and in a folder that exists or can be made.
fn file_out(path: &Path) -> Result<PathBuf, SimJobError> {
    if path.is_dir() {
        return Err(SimJobError::OutPath {
            path: path.to_owned(),
            problem: "is a folder; give a file name".to_owned(),
        });
    }
    if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        creatable_dir(path, parent)?;
    }
    Ok(path.to_owned())
}

/// A folder that exists or can be made.
fn dir_out(path: &Path) -> Result<PathBuf, SimJobError> {
    creatable_dir(path, path)?;
    Ok(path.to_owned())
}

/// `dir` is a folder, or its nearest existing ancestor is (so it can be created).
fn creatable_dir(flag_path: &Path, dir: &Path) -> Result<(), SimJobError> {
    let mut p = Some(dir);
    while let Some(d) = p {
        if d.as_os_str().is_empty() {
            return Ok(());
        }
        if d.exists() {
            return if d.is_dir() {
                Ok(())
            } else {
                Err(SimJobError::OutPath {
                    path: flag_path.to_owned(),
                    problem: format!(
                        "{} exists and is not a folder, so no folder can be made there",
                        d.display()
                    ),
                })
            };
        }
        p = d.parent();
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use clap::Parser;

    use super::*;
    use crate::cli::{Cli, TopCommand};

    fn parse(line: &str) -> Result<SimJob, SimJobError> {
        let argv = std::iter::once("zfocus").chain(line.split_whitespace());
        let cli = Cli::try_parse_from(argv).expect("parses");
        match cli.command {
            TopCommand::Sim(args) => validate(args),
            other => panic!("not sim: {other:?}"),
        }
    }

    #[test]
    fn the_issue_examples_validate() {
        let c = parse("sim stack --scene platform-a --z-from-um -3 --z-to-um 3 --step-um 0.01 --seed 1 --out stack.tif").unwrap();
        let SimCommand::Stack { z_um, csv, .. } = c.command else {
            panic!()
        };
        assert_eq!(z_um.len(), 601);
        assert!((z_um[600] - 3.0).abs() < 1e-9);
        assert_eq!(csv, PathBuf::from("stack.csv"));

        let c = parse("sim video --scene robot-a --trajectory sine --amplitude-um 2 --period-s 5 --fps 50 --duration-s 20 --out video.tif").unwrap();
        let SimCommand::Video { frames, pose, .. } = c.command else {
            panic!()
        };
        assert_eq!(frames, 1000);
        assert_eq!(pose, Some(Pose::default()));

        let c = parse("sim dataset --scene pipette --from-um -120 --to-um 120 --spacing-um 30 --per-class 200 --seed 7 --out data/").unwrap();
        let SimCommand::Dataset { centers_um, .. } = c.command else {
            panic!()
        };
        assert_eq!(
            centers_um,
            vec![-120.0, -90.0, -60.0, -30.0, 0.0, 30.0, 60.0, 90.0, 120.0]
        );

        let c = parse("sim frame --scene pipette --defocus-um 60 --out frame.png --json").unwrap();
        assert!(c.json);
        assert!(matches!(
            c.command,
            SimCommand::Frame {
                tiff: false,
                pose: None,
                ..
            }
        ));

        let c = parse("sim sheet --out docs/img/").unwrap();
        let SimCommand::Sheet { scenes, frames, .. } = c.command else {
            panic!()
        };
        assert_eq!(scenes.len(), 5);
        assert_eq!(frames, 9);
    }

    #[test]
    fn ranges_steps_and_numbers_are_checked() {
        let e = parse(
            "sim stack --scene platform-a --z-from-um 3 --z-to-um -3 --step-um 0.01 --out s.tif",
        )
        .unwrap_err();
        assert_eq!(
            e.to_string(),
            "--z-from-um (3) must be below --z-to-um (-3)"
        );
        let e = parse(
            "sim stack --scene platform-a --z-from-um -3 --z-to-um 3 --step-um 0 --out s.tif",
        )
        .unwrap_err();
        assert_eq!(e.to_string(), "--step-um must be above zero, got 0");
        let e = parse(
            "sim stack --scene platform-a --z-from-um NaN --z-to-um 3 --step-um 1 --out s.tif",
        )
        .unwrap_err();
        assert_eq!(
            e.to_string(),
            "--z-from-um must be a finite number, got NaN"
        );
        let e = parse(
            "sim stack --scene platform-a --z-from-um -3 --z-to-um 3 --step-um 0.00001 --out s.tif",
        )
        .unwrap_err();
        assert!(matches!(e, SimJobError::TooManyFrames { .. }), "{e}");
        let e = parse("sim video --scene robot-a --fps -1 --out v.tif").unwrap_err();
        assert_eq!(
            e,
            SimJobError::NotPositive {
                flag: "--fps",
                value: -1.0
            }
        );
        let e = parse("sim dataset --scene pipette --from-um -120 --to-um 100 --spacing-um 30 --per-class 2 --out d").unwrap_err();
        assert!(matches!(e, SimJobError::NotAGrid { .. }), "{e}");
        let e = parse("sim dataset --scene pipette --from-um -120 --to-um 120 --spacing-um 30 --per-class 0 --out d").unwrap_err();
        assert!(matches!(
            e,
            SimJobError::NotPositive {
                flag: "--per-class",
                ..
            }
        ));
        let e = parse("sim frame --scene pipette --defocus-um 2e4 --out f.png").unwrap_err();
        assert!(matches!(
            e,
            SimJobError::OutOfRange {
                flag: "--defocus-um",
                ..
            }
        ));
        let e = parse("sim frame --scene pipette --defocus-um 1 --bit-depth 10 --out f.png")
            .unwrap_err();
        assert_eq!(
            e.to_string(),
            "--bit-depth 10 is not supported: use 8, 12 or 16"
        );
    }

    #[test]
    fn poses_only_for_robots() {
        let e = parse("sim frame --scene platform-a --defocus-um 0 --pitch-deg 10 --out f.png")
            .unwrap_err();
        assert_eq!(
            e.to_string(),
            "--pitch-deg: scene `platform-a` has no pose; only robot-a and robot-b take --pitch-deg, --roll-deg and --yaw-deg"
        );
        let c = parse(
            "sim frame --scene robot-b --defocus-um 0 --pitch-deg 10 --yaw-deg 400 --out f.png",
        )
        .unwrap();
        assert!(matches!(
            c.command,
            SimCommand::Frame {
                pose: Some(Pose {
                    pitch_deg: 10.0,
                    roll_deg: 0.0,
                    yaw_deg: 400.0
                }),
                ..
            }
        ));
        let e = parse("sim frame --scene robot-b --defocus-um 0 --roll-deg 95 --out f.png")
            .unwrap_err();
        assert!(matches!(
            e,
            SimJobError::OutOfRange {
                flag: "--roll-deg",
                ..
            }
        ));
    }

    #[test]
    fn outputs_are_checked_before_work() {
        let e = parse(
            "sim stack --scene platform-a --z-from-um -1 --z-to-um 1 --step-um 1 --out s.png",
        )
        .unwrap_err();
        assert!(matches!(e, SimJobError::OutExtension { .. }), "{e}");
        let e = parse("sim frame --scene platform-a --defocus-um 0 --out f.jpg").unwrap_err();
        assert_eq!(
            e.to_string(),
            "--out f.jpg: the image must end in .png, .tif or .tiff"
        );
        // A folder under a file cannot be made.
        let file = std::env::temp_dir().join(format!("zfocus-sim-config-{}", std::process::id()));
        std::fs::write(&file, b"x").unwrap();
        let bad = file.join("data");
        let e = parse(&format!("sim sheet --out {}", bad.display())).unwrap_err();
        assert!(e.to_string().contains("exists and is not a folder"), "{e}");
        // A folder where the image should go.
        let folder = file.with_extension("png");
        std::fs::create_dir_all(&folder).unwrap();
        let e = parse(&format!(
            "sim frame --scene pipette --defocus-um 0 --out {}",
            folder.display()
        ))
        .unwrap_err();
        assert!(e.to_string().contains("is a folder"), "{e}");
        std::fs::remove_file(&file).unwrap();
        std::fs::remove_dir(&folder).unwrap();
    }

    #[test]
    fn unknown_scenes_list_the_valid_ones() {
        let e = Cli::try_parse_from([
            "zfocus",
            "sim",
            "frame",
            "--scene",
            "platform-c",
            "--defocus-um",
            "0",
            "--out",
            "f.png",
        ])
        .unwrap_err();
        let text = e.to_string();
        assert!(text.contains("platform-c"), "{text}");
        for name in Scene::NAMES {
            assert!(text.contains(name), "{name} missing from {text}");
        }
    }
}
