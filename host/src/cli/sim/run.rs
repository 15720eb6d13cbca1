//! Carrying out one validated `zfocus sim` command: render with the simulated camera,
//! write the files, and say what was written. The only place here that uses `anyhow`.

use std::io::IsTerminal as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context as _;
use indicatif::{ProgressBar, ProgressStyle};
use zfocus::frames::sim_camera::{
    camera_pose, to_frame, FixedStage, Mount, SimCamera, SimCameraConfig, StageFn,
};
use zfocus::frames::write::{write_png, ImageJMeta, StackAxis};
use zfocus::frames::{
    ContactSheet, CsvWriter, Frame, FrameSource, GroundTruth, Pose, SheetTile, TiffStackWriter,
};
use zfocus_hil_sim::camera::{frame_seed, Camera, RandomWalk, Scene, SceneRenderer, Trajectory};

use super::config::{CameraSetup, Motion, SimCommand, SimConfig};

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
pub fn run(config: &SimConfig) -> anyhow::Result<SimReport> {
    let started = Instant::now();
    let mut report = match &config.command {
        SimCommand::Stack { .. } => stack(&config.command)?,
        SimCommand::Video { .. } => video(&config.command)?,
        SimCommand::Dataset { .. } => dataset(&config.command)?,
        SimCommand::Frame { .. } => frame(&config.command)?,
        SimCommand::Sheet { .. } => sheet(&config.command)?,
    };
    report.elapsed_s = started.elapsed().as_secs_f64();
    Ok(report)
}

/// The scene's renderer with its own camera preset at `bit_depth`.
fn renderer(setup: &CameraSetup) -> anyhow::Result<SceneRenderer> {
    let scene = Scene::by_name(setup.scene)?;
    let mut camera = scene.camera_config();
    camera.bit_depth = setup.bit_depth;
    let camera = Camera::new(camera)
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
fn record<T: zfocus::frames::sim_camera::StageTruth>(
    command: &'static str,
    scene: &'static str,
    mut camera: SimCamera<T>,
    frames: usize,
    axis: StackAxis,
    out: &Path,
    csv: &Path,
    header: &[&str],
    row: impl Fn(&Frame, &GroundTruth) -> Vec<String>,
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
    while let Some(frame) = camera.next_frame()? {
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
    let positions = z_um.clone();
    let fps = *fps;
    // The stage is at the i-th position for frame i (exposed at i / fps); the object
    // rides it, so whichever axis carries it gets the sweep.
    let sweep = StageFn(move |t_s: f64| {
        let i = ((t_s * fps).round().max(0.0) as usize).min(positions.len() - 1);
        (positions[i], positions[i])
    });
    let cam = SimCamera::new(
        renderer,
        sweep,
        SimCameraConfig {
            object: Trajectory::Static { z_um: 0.0 },
            focal_plane_z_um: 0.0,
            mount,
            pose: *pose,
            fps,
            frames: Some(z_um.len()),
            seed: camera.seed,
        },
    );
    let has_pose = pose.is_some();
    let mut header = vec!["frame", "time_s", "stage_z_um", "defocus_um"];
    header.extend_from_slice(pose_header(has_pose));
    record(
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
    )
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
    let cam = SimCamera::new(
        renderer,
        FixedStage {
            piezo_um: *stage_z_um,
            manipulator_um: *stage_z_um,
        },
        SimCameraConfig {
            object,
            focal_plane_z_um: 0.0,
            mount,
            pose: *pose,
            fps: *fps,
            frames: Some(*frames),
            seed: camera.seed,
        },
    );
    let mut header = vec!["frame", "time_s", "object_z_um", "stage_z_um", "defocus_um"];
    header.extend_from_slice(pose_header(pose.is_some()));
    record(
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
            let stage = t.stage_z_um.unwrap_or(0.0);
            // defocus = object z + stage z - focal plane (0).
            let mut r = vec![
                f.index.to_string(),
                num(f.timestamp_s),
                num(t.defocus_um - stage),
                num(stage),
                num(t.defocus_um),
            ];
            r.extend(pose_fields(t.pose));
            r
        },
    )
}

/// A uniform number in [0, 1) from `seed`, stream `salt`, draw `n`: 53 bits of a
/// SplitMix64 hash, so data sets do not depend on any RNG crate's version.
fn uniform(seed: u64, salt: u64, n: u64) -> f64 {
    let h = frame_seed(seed ^ salt.wrapping_mul(0xD1B5_4A32_D192_ED03), n);
    (h >> 11) as f64 / (1u64 << 53) as f64
}

fn dataset(command: &SimCommand) -> anyhow::Result<SimReport> {
    let SimCommand::Dataset {
        camera,
        centers_um,
        spacing_um,
        per_class,
        max_tilt_deg,
        out,
    } = command
    else {
        unreachable!("dataset() is called for data sets only")
    };
    let mut renderer = renderer(camera)?;
    let takes_pose = renderer.scene().takes_pose();
    std::fs::create_dir_all(out)
        .with_context(|| format!("cannot create the folder {}", out.display()))?;
    let digits = per_class.saturating_sub(1).to_string().len().max(4);
    let mut header = vec!["file", "class", "class_center_um", "defocus_um"];
    header.extend_from_slice(pose_header(takes_pose));
    let labels = out.join("labels.csv");
    let mut table = CsvWriter::create(&labels, &header)?;
    let total = centers_um.len() * per_class;
    let bar = progress(total, "dataset");
    let mut range = Range::new();
    let mut shape = (0, 0, 8);
    for (class, &center) in centers_um.iter().enumerate() {
        for j in 0..*per_class {
            let n = (class * per_class + j) as u64;
            // Uniform within [centre - spacing/2, centre + spacing/2).
            let defocus_um = center + (uniform(camera.seed, 1, n) - 0.5) * spacing_um;
            let pose = takes_pose.then(|| Pose {
                pitch_deg: (2.0 * uniform(camera.seed, 2, n) - 1.0) * max_tilt_deg,
                roll_deg: (2.0 * uniform(camera.seed, 3, n) - 1.0) * max_tilt_deg,
                yaw_deg: 360.0 * uniform(camera.seed, 4, n),
            });
            let rendered = renderer
                .render(
                    defocus_um,
                    pose.map(camera_pose),
                    frame_seed(camera.seed, n),
                )
                .with_context(|| format!("cannot render image {n} (class {class})"))?;
            let frame = to_frame(rendered, n as usize, 0.0, None);
            let file = format!("c{class:02}_{j:0digits$}.png");
            write_png(out.join(&file), &frame)?;
            let mut row = vec![file, class.to_string(), num(center), num(defocus_um)];
            row.extend(pose_fields(pose));
            table.write_row(&row)?;
            range.add(defocus_um);
            shape = (frame.width_px, frame.height_px, frame.bit_depth);
            bar.inc(1);
        }
    }
    bar.finish_and_clear();
    table.finish()?;
    Ok(SimReport {
        command: "dataset",
        scenes: vec![camera.scene],
        frames: total,
        width_px: shape.0,
        height_px: shape.1,
        bit_depth: shape.2,
        pixel_um: renderer.camera().sample_um(),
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

fn sheet(command: &SimCommand) -> anyhow::Result<SimReport> {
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
            bit_depth: zfocus_hil_sim::camera::BitDepth::Eight,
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
    fn labels_are_signed_micrometres() {
        assert_eq!(label_um(-3.0), "-3 um");
        assert_eq!(label_um(0.0), "0 um");
        assert_eq!(label_um(-0.0), "0 um");
        assert_eq!(label_um(0.75), "+0.75 um");
        assert_eq!(label_um(-1.5), "-1.5 um");
        assert_eq!(label_um(120.0), "+120 um");
    }
}
