//! `zfocus sim dataset`: the labelled data set of the CNN classifiers (paper 1's
//! training images): seeded draws of depth class, pose and, for the pipette, yaw and
//! position, one PNG each and a `labels.csv`.

use anyhow::Context as _;
use zfocus::frames::write::write_png;
use zfocus::frames::{CsvWriter, Pose};
use zfocus::outfile::AtomicFolder;
use zfocus::sim::camera::{camera_pose, to_frame};
use zfocus::sim::{frame_seed, Scene, SceneRenderer};

use super::config::SimCommand;
use super::shared::{
    num, pose_fields, pose_header, progress, renderer_for_scene, Range, SimReport,
};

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

pub fn dataset(command: &SimCommand) -> anyhow::Result<SimReport> {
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
}
