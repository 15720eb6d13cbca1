//! Carrying out one validated `zfocus sim` command: render with the simulated camera,
//! write the files, and say what was written. The only place here that uses `anyhow`.

use std::io::IsTerminal as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context as _;
use indicatif::{ProgressBar, ProgressStyle};
use zfocus::frames::write::{write_png, ImageJMeta, StackAxis};
use zfocus::frames::{
    ContactSheet, CsvWriter, Frame, FrameSource, GroundTruth, Pose, SheetTile, TiffStackWriter,
};
use zfocus::outfile::{AtomicFolder, Outputs};
use zfocus::sim::camera::{camera_pose, to_frame, Mount, RigStage, SimCamera, SimCameraConfig};
use zfocus::sim::SimSession;
use zfocus::sim::{frame_seed, Microscope, RandomWalk, Scene, SceneRenderer, Trajectory};
use zfocus::{Axis, SerialStage, Stage as _};

use super::config::{CameraSetup, Motion, SimCommand, SimJob};

/// What a command wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct SimReport {
    /// The subcommand, e.g. "stack".
    pub command: &'static str,
    /// The scene(s).
    pub scenes: Vec<&'static str>,
    /// Frames (images) rendered.
    pub frames: usize,
    /// Frame size, px.
    pub width_px: u32,
    /// Frame size, px.
    pub height_px: u32,
    /// Camera bits.
    pub bit_depth: u8,
    /// Sample-plane pixel size, um (of the first scene).
    pub pixel_um: f64,
    /// Files written, the main one first.
    pub files: Vec<PathBuf>,
    /// Smallest and largest defocus rendered, um.
    pub defocus_range_um: (f64, f64),
    /// Wall time, seconds.
    pub elapsed_s: f64,
}

/// Runs `config`.
pub fn run(config: &SimJob) -> anyhow::Result<SimReport> {
    let started = Instant::now();
    check_outputs(config)?;
    let mut report = match &config.command {
        SimCommand::Stack { .. } => stack(&config.command)?,
        SimCommand::Video { .. } => video(&config.command)?,
        SimCommand::Dataset { .. } => dataset(&config.command)?,
        SimCommand::Frame { .. } => frame(&config.command)?,
        SimCommand::Sheet { .. } => sheet(&config.command, config.force)?,
    };
    report.elapsed_s = started.elapsed().as_secs_f64();
    Ok(report)
}

/// Refuses, before anything is rendered, outputs that exist (without --force); the
/// sheets' names are checked as they are written.
fn check_outputs(config: &SimJob) -> anyhow::Result<()> {
    let mut outputs = Outputs::new(config.force);
    match &config.command {
        SimCommand::Stack { out, csv, .. } | SimCommand::Video { out, csv, .. } => {
            outputs.check_file(out)?;
            outputs.check_file(csv)?;
        }
        SimCommand::Frame { out, .. } => outputs.check_file(out)?,
        SimCommand::Dataset { out, .. } => outputs.check_folder(out, is_dataset_file)?,
        SimCommand::Sheet { .. } => {}
    }
    Ok(())
}

/// Whether `name` is a file `sim dataset` writes: `labels.csv` or `cNN_NNNN.png`.
fn is_dataset_file(name: &std::ffi::OsStr) -> bool {
    let Some(name) = name.to_str() else {
        return false;
    };
    if name == "labels.csv" {
        return true;
    }
    let Some(stem) = name.strip_prefix('c').and_then(|n| n.strip_suffix(".png")) else {
        return false;
    };
    let digits = |s: &str| !s.is_empty() && s.bytes().all(|b| b.is_ascii_digit());
    stem.split_once('_')
        .is_some_and(|(class, j)| digits(class) && digits(j))
}

/// The scene's renderer with its own camera preset at `bit_depth`.
fn renderer(setup: &CameraSetup) -> anyhow::Result<SceneRenderer> {
    renderer_for_scene(Scene::by_name(setup.scene)?, setup)
}

/// [`renderer`] for a scene with its own parameters.
fn renderer_for_scene(scene: Scene, setup: &CameraSetup) -> anyhow::Result<SceneRenderer> {
    let mut camera = scene.camera_config();
    camera.bit_depth = setup.bit_depth;
    let camera = Microscope::new(camera)
        .with_context(|| format!("cannot set up the camera for scene {}", setup.scene))?;
    SceneRenderer::new(scene, &camera)
        .with_context(|| format!("cannot prepare scene {}", setup.scene))
}

/// A progress bar on stderr when it is a terminal, else one that draws nothing.
fn progress(len: usize, what: &str) -> ProgressBar {
    if !std::io::stderr().is_terminal() {
        return ProgressBar::hidden();
    }
    let bar = ProgressBar::new(len as u64);
    let style = ProgressStyle::with_template(
        "{msg:>10} [{bar:40}] {pos}/{len} frames, {per_sec}, {eta} left",
    )
    .map(|s| s.progress_chars("=> "))
    .unwrap_or_else(|_| ProgressStyle::default_bar());
    bar.set_style(style);
    bar.set_message(what.to_owned());
    bar
}

/// Creates the folder that will hold `path`, if it has one.
fn create_parent(path: &Path) -> anyhow::Result<()> {
    match path.parent().filter(|p| !p.as_os_str().is_empty()) {
        Some(dir) => std::fs::create_dir_all(dir)
            .with_context(|| format!("cannot create the folder {}", dir.display())),
        None => Ok(()),
    }
}

fn pose_header(pose: bool) -> &'static [&'static str] {
    if pose {
        &["pitch_deg", "roll_deg", "yaw_deg"]
    } else {
        &[]
    }
}

fn pose_fields(p: Option<Pose>) -> Vec<String> {
    p.map(|p| vec![num(p.pitch_deg), num(p.roll_deg), num(p.yaw_deg)])
        .unwrap_or_default()
}

fn num(x: f64) -> String {
    zfocus::frames::write::csv_number(x)
}

struct Range(f64, f64);

impl Range {
    fn new() -> Range {
        Range(f64::INFINITY, f64::NEG_INFINITY)
    }
    fn add(&mut self, x: f64) {
        self.0 = self.0.min(x);
        self.1 = self.1.max(x);
    }
}

/// Renders every frame of `camera` into a TIFF stack and a CSV row each.
#[allow(clippy::too_many_arguments)]
fn record<T: zfocus::sim::camera::StageTruth>(
    command: &'static str,
    scene: &'static str,
    mut camera: SimCamera<T>,
    frames: usize,
    axis: StackAxis,
    out: &Path,
    csv: &Path,
    header: &[&str],
    row: impl Fn(&Frame, &GroundTruth) -> Vec<String>,
    mut before_frame: impl FnMut(usize) -> anyhow::Result<()>,
) -> anyhow::Result<SimReport> {
    create_parent(out)?;
    let pixel_um = camera.renderer().camera().sample_um();
    let mut tiff = TiffStackWriter::create(
        out,
        Some(ImageJMeta {
            frames,
            axis,
            pixel_um: Some(pixel_um),
        }),
    )?;
    let mut table = CsvWriter::create(csv, header)?;
    let bar = progress(frames, command);
    let mut range = Range::new();
    let mut shape = (0, 0, 8);
    let mut n = 0;
    while camera.remaining() != Some(0) {
        before_frame(n)?;
        let Some(frame) = camera.next_frame()? else {
            break;
        };
        let truth = frame
            .truth
            .context("the simulated camera gave a frame without ground truth")?;
        range.add(truth.defocus_um);
        tiff.write(&frame)?;
        table.write_row(&row(&frame, &truth))?;
        shape = (frame.width_px, frame.height_px, frame.bit_depth);
        n += 1;
        bar.inc(1);
    }
    bar.finish_and_clear();
    tiff.finish()?;
    table.finish()?;
    Ok(SimReport {
        command,
        scenes: vec![scene],
        frames: n,
        width_px: shape.0,
        height_px: shape.1,
        bit_depth: shape.2,
        pixel_um,
        files: vec![out.to_owned(), csv.to_owned()],
        defocus_range_um: (range.0, range.1),
        elapsed_s: 0.0,
    })
}

fn stack(command: &SimCommand) -> anyhow::Result<SimReport> {
    let SimCommand::Stack {
        camera,
        pose,
        z_um,
        step_um,
        fps,
        out,
        csv,
    } = command
    else {
        unreachable!("stack() is called for stacks only")
    };
    let renderer = renderer(camera)?;
    let mount = Mount::for_scene(renderer.scene());
    let mut rig = BoundRig::start(mount)?;
    let focal = rig.focal_plane_um;
    // Settle at the first position before the first exposure (camera time 0).
    rig.move_and_settle(focal + z_um[0])?;
    let (sim, stage, axis) = (rig.sim.rig(), &mut rig.stage, rig.axis);
    let cam = SimCamera::new(
        renderer,
        RigStage::new(sim),
        SimCameraConfig {
            object: Trajectory::Static { z_um: 0.0 },
            focal_plane_z_um: focal,
            mount,
            pose: *pose,
            fps: *fps,
            frames: Some(z_um.len()),
            seed: camera.seed,
        },
    );
    let has_pose = pose.is_some();
    let mut header = vec!["frame", "time_s", "stage_z_um", "defocus_um"];
    header.extend_from_slice(pose_header(has_pose));
    let report = record(
        "stack",
        camera.scene,
        cam,
        z_um.len(),
        StackAxis::Z {
            spacing_um: *step_um,
        },
        out,
        csv,
        &header,
        |f, t| {
            let mut r = vec![
                f.index.to_string(),
                num(f.timestamp_s),
                num(t.stage_z_um.unwrap_or(f64::NAN)),
                num(t.defocus_um),
            ];
            r.extend(pose_fields(t.pose));
            r
        },
        // Frame i's move is commanded after frame i - 1's exposure; the rig runs to
        // frame i's exposure time (1 / fps later) before it is rendered.
        |i| {
            if i > 0 {
                stage
                    .move_to(axis, focal + z_um[i])
                    .with_context(|| format!("cannot move the simulated {axis:?} for frame {i}"))?;
            }
            Ok(())
        },
    )?;
    rig.shutdown();
    Ok(report)
}

/// A simulated rig (stepped clock: deterministic, faster than real time) and its stage,
/// for `stack` and `video`: the object rides the axis that carries it, and the frames
/// render the axis's true position at each exposure.
struct BoundRig {
    sim: SimSession,
    stage: SerialStage,
    axis: Axis,
    /// The focal plane, in the axis's coordinates: the middle of its soft limits (the
    /// piezo's mid-travel, the manipulator's park position), so sweeps have room on both
    /// sides.
    focal_plane_um: f64,
}

impl BoundRig {
    fn start(mount: Mount) -> anyhow::Result<BoundRig> {
        let sim = SimSession::stepped().context("cannot start the simulated rig")?;
        let mut stage = sim
            .stage()
            .context("cannot open the simulated rig's port")?;
        let axis = match mount {
            Mount::Piezo => Axis::Piezo,
            Mount::Manipulator => Axis::Manipulator,
        };
        let info = stage
            .info()
            .context("cannot read the simulated rig's axes")?;
        let d = info
            .axis(axis)
            .with_context(|| format!("the simulated rig has no {axis:?} axis"))?;
        let focal_plane_um = 0.5 * (d.min_um + d.max_um);
        Ok(BoundRig {
            sim,
            stage,
            axis,
            focal_plane_um,
        })
    }

    /// Moves to `position_um` and runs the rig until the axis has settled.
    fn move_and_settle(&mut self, position_um: f64) -> anyhow::Result<()> {
        let axis = self.axis;
        self.stage
            .move_to(axis, position_um)
            .with_context(|| format!("cannot move the simulated {axis:?} to {position_um} um"))?;
        for _ in 0..200 {
            self.sim
                .rig()
                .advance(zfocus_firmware::Duration::from_millis(10));
            let status = self
                .stage
                .status()
                .context("cannot read the simulated rig")?;
            if status.axis(axis).is_some_and(|a| !a.moving) {
                return Ok(());
            }
        }
        anyhow::bail!("the simulated {axis:?} did not settle at {position_um} um within 2 s")
    }

    fn shutdown(self) {
        drop(self.stage);
        self.sim.shutdown();
    }
}

fn video(command: &SimCommand) -> anyhow::Result<SimReport> {
    let SimCommand::Video {
        camera,
        pose,
        motion,
        center_um,
        amplitude_um,
        period_s,
        stage_z_um,
        fps,
        frames,
        out,
        csv,
    } = command
    else {
        unreachable!("video() is called for videos only")
    };
    let renderer = renderer(camera)?;
    let mount = Mount::for_scene(renderer.scene());
    let duration_s = *frames as f64 / fps;
    let object = match *motion {
        Motion::Static => Trajectory::Static { z_um: *center_um },
        Motion::Sine => Trajectory::sine(*center_um, *amplitude_um, *period_s)?,
        Motion::Triangle => Trajectory::triangle(*center_um, *amplitude_um, *period_s)?,
        Motion::RandomWalk { rms_step_um } => Trajectory::RandomWalk(RandomWalk::new(
            *center_um,
            rms_step_um,
            1.0 / fps,
            (center_um - amplitude_um, center_um + amplitude_um),
            duration_s,
            camera.seed,
        )?),
    };
    let mut rig = BoundRig::start(mount)?;
    let focal = rig.focal_plane_um;
    rig.move_and_settle(focal + stage_z_um)?;
    let cam = SimCamera::new(
        renderer,
        RigStage::new(rig.sim.rig()),
        SimCameraConfig {
            object,
            focal_plane_z_um: focal,
            mount,
            pose: *pose,
            fps: *fps,
            frames: Some(*frames),
            seed: camera.seed,
        },
    );
    let mut header = vec!["frame", "time_s", "object_z_um", "stage_z_um", "defocus_um"];
    header.extend_from_slice(pose_header(pose.is_some()));
    let report = record(
        "video",
        camera.scene,
        cam,
        *frames,
        StackAxis::Time {
            interval_s: 1.0 / fps,
        },
        out,
        csv,
        &header,
        |f, t| {
            let stage = t.stage_z_um.unwrap_or(focal);
            // defocus = object z + stage z - focal plane.
            let mut r = vec![
                f.index.to_string(),
                num(f.timestamp_s),
                num(t.defocus_um - (stage - focal)),
                num(stage),
                num(t.defocus_um),
            ];
            r.extend(pose_fields(t.pose));
            r
        },
        |_| Ok(()),
    )?;
    rig.shutdown();
    Ok(report)
}

/// A uniform number in [0, 1) from `seed`, stream `salt`, draw `n`: 53 bits of a
/// SplitMix64 hash, so data sets do not depend on any RNG crate's version.
fn uniform(seed: u64, salt: u64, n: u64) -> f64 {
    let h = frame_seed(seed ^ salt.wrapping_mul(0xD1B5_4A32_D192_ED03), n);
    (h >> 11) as f64 / (1u64 << 53) as f64
}

/// Pipette data sets: the in-plane angles the pipette takes, relative to the scene's
/// (each one multi-slice precomputation, so a few), and the largest shift of the
/// pipette in the frame in each direction, pixels (free: the frame's window moves
/// within the camera's guard band). With the shift drawn per image, no two images show
/// the pipette at the same place and angle, so a classifier cannot learn one image.
const PIPETTE_YAWS_DEG: [f64; 5] = [-4.0, -2.0, 0.0, 2.0, 4.0];
const PIPETTE_MAX_SHIFT_PX: i64 = 20;

/// The pose of one pipette image: angle index into [`PIPETTE_YAWS_DEG`] and shift.
#[derive(Debug, Clone, Copy, PartialEq)]
struct PipetteDraw {
    yaw: usize,
    shift_px: [i64; 2],
}

impl PipetteDraw {
    fn new(seed: u64, n: u64) -> PipetteDraw {
        let k = PIPETTE_YAWS_DEG.len();
        let span = 2 * PIPETTE_MAX_SHIFT_PX + 1;
        let pick = |salt: u64, m: usize| ((uniform(seed, salt, n) * m as f64) as usize).min(m - 1);
        let shift = |salt: u64| pick(salt, span as usize) as i64 - PIPETTE_MAX_SHIFT_PX;
        PipetteDraw {
            yaw: pick(5, k),
            shift_px: [shift(6), shift(7)],
        }
    }
}

/// A pitch or roll from the uniform draw `u` in [0, 1): uniform in +-`max_deg`, or,
/// with a grid step, one of the grid's points -max, -max + step, ..., +max, each
/// equally likely.
fn tilt(u: f64, max_deg: f64, step_deg: Option<f64>) -> f64 {
    match step_deg {
        None => (2.0 * u - 1.0) * max_deg,
        Some(step) => {
            let points = (2.0 * max_deg / step).round() as usize + 1;
            let k = ((u * points as f64) as usize).min(points - 1);
            -max_deg + k as f64 * step
        }
    }
}

/// Pitch and roll of grid cell `k` (pitch-major, each from -max in `step` steps), for
/// `--pose-cycle`; `k` wraps at the cell count.
fn grid_cell(k: usize, max_deg: f64, step_deg: f64) -> (f64, f64) {
    let points = (2.0 * max_deg / step_deg).round() as usize + 1;
    let k = k % (points * points);
    let at = |i: usize| -max_deg + i as f64 * step_deg;
    (at(k / points), at(k % points))
}

fn dataset(command: &SimCommand) -> anyhow::Result<SimReport> {
    let SimCommand::Dataset {
        camera,
        centers_um,
        spacing_um: _,
        per_class,
        max_tilt_deg,
        depth_jitter_um,
        pose_step_deg,
        pose_cycle,
        yaw_deg,
        out,
    } = command
    else {
        unreachable!("dataset() is called for data sets only")
    };
    let scene = Scene::by_name(camera.scene)?;
    let pipette = match &scene {
        Scene::Pipette(p) => Some(p.clone()),
        _ => None,
    };
    let takes_pose = scene.takes_pose();
    // Filled under a temporary name and put in place whole: no stale image of an
    // earlier data set can mix in, and an interrupted run leaves nothing.
    let folder = AtomicFolder::create(out)?;
    let final_out = out;
    let out = &folder.temp_path().to_owned();
    let digits = per_class.saturating_sub(1).to_string().len().max(4);
    let mut header = vec!["file", "class", "class_center_um", "defocus_um"];
    header.extend_from_slice(pose_header(takes_pose));
    if pipette.is_some() {
        header.extend_from_slice(&["yaw_deg", "tip_x_um", "tip_y_um"]);
    }
    let mut table = CsvWriter::create(out.join("labels.csv"), &header)?;
    let total = centers_um.len() * per_class;

    // Every image's draw first; pipette images are then rendered angle by angle (one
    // precomputation each) and the labels written in image order.
    struct Item {
        class: usize,
        j: usize,
        center: f64,
        defocus_um: f64,
        pose: Option<Pose>,
        pipette: Option<PipetteDraw>,
    }
    let mut items = Vec::with_capacity(total);
    for (class, &center) in centers_um.iter().enumerate() {
        for j in 0..*per_class {
            let n = (class * per_class + j) as u64;
            // Uniform within [centre - jitter/2, centre + jitter/2) (jitter: the
            // spacing unless narrowed), so the default fills each class interval.
            let defocus_um = center + (uniform(camera.seed, 1, n) - 0.5) * depth_jitter_um;
            let pose = takes_pose.then(|| {
                let (pitch_deg, roll_deg) = match pose_step_deg {
                    Some(step) if *pose_cycle => grid_cell(n as usize, *max_tilt_deg, *step),
                    _ => (
                        tilt(uniform(camera.seed, 2, n), *max_tilt_deg, *pose_step_deg),
                        tilt(uniform(camera.seed, 3, n), *max_tilt_deg, *pose_step_deg),
                    ),
                };
                Pose {
                    pitch_deg,
                    roll_deg,
                    yaw_deg: yaw_deg.unwrap_or_else(|| 360.0 * uniform(camera.seed, 4, n)),
                }
            });
            let pipette = pipette.as_ref().map(|_| PipetteDraw::new(camera.seed, n));
            items.push(Item {
                class,
                j,
                center,
                defocus_um,
                pose,
                pipette,
            });
        }
    }
    // A new pose (or pipette angle) costs a precomputation: render the images pose by
    // pose. Each image's noise comes from its own index, so the order changes no byte.
    let mut order: Vec<usize> = (0..total).collect();
    order.sort_by(|&a, &b| {
        let key = |n: usize| {
            let p = items[n].pose.unwrap_or_default();
            (
                items[n].pipette.map(|d| d.yaw),
                [p.pitch_deg, p.roll_deg, p.yaw_deg],
            )
        };
        let (ka, kb) = (key(a), key(b));
        ka.0.cmp(&kb.0).then_with(|| {
            ka.1.iter()
                .zip(kb.1.iter())
                .map(|(x, y)| x.total_cmp(y))
                .find(|o| o.is_ne())
                .unwrap_or(std::cmp::Ordering::Equal)
        })
    });

    let bar = progress(total, "dataset");
    let mut range = Range::new();
    let mut shape = (0, 0, 8);
    let mut rows: Vec<Vec<String>> = vec![Vec::new(); total];
    let mut current: Option<(Option<usize>, SceneRenderer)> = None;
    let mut pixel_um = 0.0;
    for n in order {
        let item = &items[n];
        let yaw = item.pipette.map(|p| p.yaw);
        if current.as_ref().map(|c| c.0) != Some(yaw) {
            let scene = match (&pipette, yaw) {
                (Some(p), Some(k)) => Scene::Pipette(zfocus::sim::PipetteParams {
                    yaw_deg: p.yaw_deg + PIPETTE_YAWS_DEG[k],
                    ..p.clone()
                }),
                _ => scene.clone(),
            };
            current = Some((yaw, renderer_for_scene(scene, camera)?));
        }
        let Some((_, renderer)) = current.as_mut() else {
            unreachable!("a renderer was just made")
        };
        pixel_um = renderer.camera().sample_um();
        let mut pipette_fields = Vec::new();
        if let (Some(p), Some(d)) = (&pipette, item.pipette) {
            renderer
                .set_shift_px(d.shift_px)
                .with_context(|| format!("cannot shift the pipette of image {n}"))?;
            pipette_fields = vec![
                num(p.yaw_deg + PIPETTE_YAWS_DEG[d.yaw]),
                num(p.tip_um[0] + d.shift_px[0] as f64 * pixel_um),
                num(p.tip_um[1] + d.shift_px[1] as f64 * pixel_um),
            ];
        }
        let rendered = renderer
            .render(
                item.defocus_um,
                item.pose.map(camera_pose),
                frame_seed(camera.seed, n as u64),
            )
            .with_context(|| format!("cannot render image {n} (class {})", item.class))?;
        let frame = to_frame(rendered, n, 0.0, None);
        let file = format!("c{:02}_{:0digits$}.png", item.class, item.j);
        write_png(out.join(&file), &frame)?;
        let mut row = vec![
            file,
            item.class.to_string(),
            num(item.center),
            num(item.defocus_um),
        ];
        row.extend(pose_fields(item.pose));
        row.extend(pipette_fields);
        rows[n] = row;
        range.add(item.defocus_um);
        shape = (frame.width_px, frame.height_px, frame.bit_depth);
        bar.inc(1);
    }
    bar.finish_and_clear();
    for row in &rows {
        table.write_row(row)?;
    }
    table.finish()?;
    folder.commit()?;
    let out = final_out;
    let labels = out.join("labels.csv");
    Ok(SimReport {
        command: "dataset",
        scenes: vec![camera.scene],
        frames: total,
        width_px: shape.0,
        height_px: shape.1,
        bit_depth: shape.2,
        pixel_um,
        files: vec![out.clone(), labels],
        defocus_range_um: (range.0, range.1),
        elapsed_s: 0.0,
    })
}

fn frame(command: &SimCommand) -> anyhow::Result<SimReport> {
    let SimCommand::Frame {
        camera,
        pose,
        defocus_um,
        out,
        tiff,
    } = command
    else {
        unreachable!("frame() is called for single frames only")
    };
    let mut renderer = renderer(camera)?;
    let rendered = renderer
        .render(
            *defocus_um,
            pose.map(camera_pose),
            frame_seed(camera.seed, 0),
        )
        .context("cannot render the frame")?;
    let frame = to_frame(rendered, 0, 0.0, None);
    create_parent(out)?;
    if *tiff {
        let mut w = TiffStackWriter::create(out, None)?;
        w.write(&frame)?;
        w.finish()?;
    } else {
        write_png(out, &frame)?;
    }
    Ok(SimReport {
        command: "frame",
        scenes: vec![camera.scene],
        frames: 1,
        width_px: frame.width_px,
        height_px: frame.height_px,
        bit_depth: frame.bit_depth,
        pixel_um: renderer.camera().sample_um(),
        files: vec![out.clone()],
        defocus_range_um: (*defocus_um, *defocus_um),
        elapsed_s: 0.0,
    })
}

/// Half-range of a scene's through-focus strip, um: a few depths of field.
fn strip_half_range_um(scene: &Scene) -> f64 {
    match scene {
        Scene::Pipette(_) => 120.0,
        _ => 3.0,
    }
}

/// For the pipette, a square window (left, top, side px) centred on its tip, inside
/// the frame.
fn tip_window(scene: &Scene, frame: &Frame, sample_um: f64) -> Option<(u32, u32, u32)> {
    let Scene::Pipette(p) = scene else {
        return None;
    };
    let side = 200.min(frame.width_px).min(frame.height_px);
    // Frame centre plus the tip's offset (x to the right, y down the rows).
    let cx = f64::from(frame.width_px) / 2.0 + p.tip_um[0] / sample_um;
    let cy = f64::from(frame.height_px) / 2.0 + p.tip_um[1] / sample_um;
    let clamp = |c: f64, len: u32| {
        (c - f64::from(side) / 2.0)
            .round()
            .clamp(0.0, f64::from(len - side)) as u32
    };
    Some((clamp(cx, frame.width_px), clamp(cy, frame.height_px), side))
}

/// The sheet file for `scene` in `dir`.
pub fn sheet_path(dir: &Path, scene: &str) -> PathBuf {
    dir.join(format!("through-focus-{scene}.png"))
}

fn label_um(d: f64) -> String {
    // At most two decimals, trailing zeros dropped; explicit sign.
    let text = format!("{d:.2}");
    let text = text.trim_end_matches('0').trim_end_matches('.');
    match text {
        "0" | "-0" => "0 um".to_owned(),
        t if d > 0.0 => format!("+{t} um"),
        t => format!("{t} um"),
    }
}

fn sheet(command: &SimCommand, force: bool) -> anyhow::Result<SimReport> {
    let SimCommand::Sheet {
        scenes,
        frames,
        tile_px,
        seed,
        out,
    } = command
    else {
        unreachable!("sheet() is called for sheets only")
    };
    // Every scene's sheet before anything is drawn; a tip sheet (some scenes) when due.
    let mut outputs = Outputs::new(force);
    for name in scenes {
        outputs.check_file(&sheet_path(out, name))?;
    }
    std::fs::create_dir_all(out)
        .with_context(|| format!("cannot create the folder {}", out.display()))?;
    let bar = progress(scenes.len() * frames, "sheet");
    let mut files = Vec::new();
    let mut first: Option<(u32, u32, u8, f64)> = None;
    let mut range = Range::new();
    for name in scenes {
        let mut renderer = renderer(&CameraSetup {
            scene: name,
            seed: *seed,
            bit_depth: zfocus::sim::BitDepth::Eight,
        })?;
        let half = strip_half_range_um(renderer.scene());
        let mut tiles = Vec::with_capacity(*frames);
        for i in 0..*frames {
            let d = -half + 2.0 * half * i as f64 / (*frames - 1) as f64;
            let rendered = renderer
                .render(d, None, frame_seed(*seed, i as u64))
                .with_context(|| format!("cannot render {name} at {d} um"))?;
            let frame = to_frame(rendered, i, 0.0, None);
            range.add(d);
            first.get_or_insert((
                frame.width_px,
                frame.height_px,
                frame.bit_depth,
                renderer.camera().sample_um(),
            ));
            tiles.push(SheetTile {
                frame,
                label: label_um(d),
            });
            bar.inc(1);
        }
        let c = renderer.camera().config();
        let title = format!(
            "{name}: defocus -{half} .. +{half} um, {}x na {}, {} um/px",
            c.magnification,
            c.na,
            renderer.camera().sample_um()
        );
        let sheet = ContactSheet {
            columns: *frames,
            tile_width_px: *tile_px,
            title: Some(title),
        }
        .render(&tiles)?;
        let path = sheet_path(out, name);
        write_png(&path, &sheet)?;
        files.push(path);
        if let Some((x, y, side)) = tip_window(
            renderer.scene(),
            &tiles[0].frame,
            renderer.camera().sample_um(),
        ) {
            // The 4x frame is too large for the tip to show at tile size: a second
            // sheet of the tip's neighbourhood, at the same defocus values.
            let crops: Vec<SheetTile> = tiles
                .iter()
                .filter_map(|t| {
                    t.frame.crop(x, y, side, side).map(|frame| SheetTile {
                        frame,
                        label: t.label.clone(),
                    })
                })
                .collect();
            let sheet = ContactSheet {
                columns: *frames,
                tile_width_px: *tile_px,
                title: Some(format!(
                    "{name} tip ({side} x {side} px around it): defocus -{half} .. +{half} um"
                )),
            }
            .render(&crops)?;
            let path = out.join(format!("through-focus-{name}-tip.png"));
            outputs.check_file(&path)?;
            write_png(&path, &sheet)?;
            files.push(path);
        }
    }
    bar.finish_and_clear();
    let (w, h, bits, pixel_um) = first.unwrap_or((0, 0, 8, 0.0));
    Ok(SimReport {
        command: "sheet",
        scenes: scenes.clone(),
        frames: scenes.len() * frames,
        width_px: w,
        height_px: h,
        bit_depth: bits,
        pixel_um,
        files,
        defocus_range_um: (range.0, range.1),
        elapsed_s: 0.0,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn uniform_draws_are_in_range_and_fixed_by_seed() {
        let a: Vec<f64> = (0..1000).map(|n| uniform(7, 1, n)).collect();
        assert!(a.iter().all(|&u| (0.0..1.0).contains(&u)));
        let mean = a.iter().sum::<f64>() / a.len() as f64;
        assert!((mean - 0.5).abs() < 0.05, "{mean}");
        assert_eq!(uniform(7, 1, 3), a[3]);
        assert_ne!(uniform(8, 1, 3), a[3]);
        assert_ne!(uniform(7, 2, 3), a[3]);
    }

    #[test]
    fn pipette_draws_cover_every_angle_and_stay_in_the_guard_band() {
        let draws: Vec<PipetteDraw> = (0..2000).map(|n| PipetteDraw::new(7, n)).collect();
        for k in 0..PIPETTE_YAWS_DEG.len() {
            assert!(draws.iter().any(|d| d.yaw == k), "angle {k} never drawn");
        }
        let m = PIPETTE_MAX_SHIFT_PX;
        for axis in 0..2 {
            let s: Vec<i64> = draws.iter().map(|d| d.shift_px[axis]).collect();
            assert!(s.iter().all(|v| (-m..=m).contains(v)));
            assert!(s.contains(&-m) && s.contains(&m), "axis {axis}");
        }
        // The preset's guard band holds the largest shift.
        let guard = zfocus::sim::CameraConfig::air_4x().guard_px as i64;
        assert!(m <= guard / 2, "{m} vs {guard}");
        assert_eq!(PipetteDraw::new(7, 11), draws[11]);
        assert_ne!(PipetteDraw::new(8, 11), draws[11]);
    }

    #[test]
    fn tilts_on_a_grid_hit_every_point_and_nothing_else() {
        let grid: Vec<f64> = (0..1000)
            .map(|n| tilt(uniform(3, 2, n), 20.0, Some(10.0)))
            .collect();
        for p in [-20.0, -10.0, 0.0, 10.0, 20.0] {
            let share = grid.iter().filter(|&&t| t == p).count() as f64 / 1000.0;
            assert!((share - 0.2).abs() < 0.05, "{p}: {share}");
        }
        assert!(grid
            .iter()
            .all(|t| [-20.0, -10.0, 0.0, 10.0, 20.0].contains(t)));
        assert_eq!(tilt(0.999_999, 20.0, Some(10.0)), 20.0);
        assert_eq!(tilt(0.0, 20.0, Some(10.0)), -20.0);
        assert_eq!(tilt(0.25, 20.0, None), -10.0);
    }

    #[test]
    fn grid_cells_run_pitch_major_and_wrap() {
        assert_eq!(grid_cell(0, 20.0, 10.0), (-20.0, -20.0));
        assert_eq!(grid_cell(1, 20.0, 10.0), (-20.0, -10.0));
        assert_eq!(grid_cell(5, 20.0, 10.0), (-10.0, -20.0));
        assert_eq!(grid_cell(24, 20.0, 10.0), (20.0, 20.0));
        assert_eq!(grid_cell(25, 20.0, 10.0), (-20.0, -20.0));
        let cells: std::collections::BTreeSet<(i64, i64)> = (0..25)
            .map(|k| grid_cell(k, 20.0, 10.0))
            .map(|(p, r)| (p as i64, r as i64))
            .collect();
        assert_eq!(cells.len(), 25);
        // A zero tilt range has one cell.
        assert_eq!(grid_cell(7, 0.0, 10.0), (0.0, 0.0));
    }

    #[test]
    fn labels_are_signed_micrometres() {
        assert_eq!(label_um(-3.0), "-3 um");
        assert_eq!(label_um(0.0), "0 um");
        assert_eq!(label_um(-0.0), "0 um");
        assert_eq!(label_um(0.75), "+0.75 um");
        assert_eq!(label_um(-1.5), "-1.5 um");
        assert_eq!(label_um(120.0), "+120 um");
    }
}
