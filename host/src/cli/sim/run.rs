//! Carrying out one validated `zfocus sim` command: render with the simulated camera,
//! write the files, and say what was written. The only place here that uses `anyhow`.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context as _;
use zfocus::frames::write::{write_png, ImageJMeta, StackAxis};
use zfocus::frames::{
    ContactSheet, CsvWriter, Frame, FrameSource, GroundTruth, SheetTile, TiffStackWriter,
};
use zfocus::outfile::Outputs;
use zfocus::sim::camera::{camera_pose, to_frame, Mount, RigStage, SimCamera, SimCameraConfig};
use zfocus::sim::SimSession;
use zfocus::sim::{frame_seed, RandomWalk, Scene, Trajectory};
use zfocus::{Axis, SerialStage, Stage as _};

use super::config::{CameraSetup, Motion, SimCommand, SimJob};
use super::dataset::dataset;
use super::shared::{
    create_parent, num, pose_fields, pose_header, progress, renderer, Range, SimReport,
};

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
            Mount::Piezo | Mount::Stacked { .. } => Axis::Piezo,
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

    /// Moves to `position_um` and runs the rig in 10 ms steps until the axis has settled.
    ///
    /// Not the stage's own wait ([`zfocus::Stage::wait_settled`]: 1 ms polls, then a
    /// 10 ms settle margin) on purpose: that ends at another instant, which moves the
    /// first frame of every stack and video by 6-20 nm, and the same seed must keep
    /// giving the same files.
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
    fn labels_are_signed_micrometres() {
        assert_eq!(label_um(-3.0), "-3 um");
        assert_eq!(label_um(0.0), "0 um");
        assert_eq!(label_um(-0.0), "0 um");
        assert_eq!(label_um(0.75), "+0.75 um");
        assert_eq!(label_um(-1.5), "-1.5 um");
        assert_eq!(label_um(120.0), "+120 um");
    }
}
