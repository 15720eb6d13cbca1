//! `zfocus sim dataset`'s pose-database options (`--pose-step-deg`, `--pose-cycle`,
//! `--yaw-deg`, `--depth-jitter-um`), end to end through the binary: the labels they promise and
//! the errors a user gets for values that make no sense.

use crate::support::{one_json_object, stderr, zfocus, Scratch};

/// labels.csv's data rows, split at commas.
fn rows(dir: &std::path::Path) -> Vec<Vec<String>> {
    let csv = std::fs::read_to_string(dir.join("labels.csv")).expect("labels.csv");
    csv.lines()
        .skip(1)
        .map(|l| l.split(',').map(str::to_owned).collect())
        .collect()
}

/// `zfocus sim dataset` of `scene` with depth classes 1 um apart from -1 um to `to_um`,
/// `per_class` images each, `extra` flags, into `out`.
fn sim_dataset(
    out: &str,
    scene: &str,
    to_um: &str,
    per_class: &str,
    extra: &[&str],
) -> std::process::Output {
    let mut args = vec![
        "sim",
        "dataset",
        "--scene",
        scene,
        "--from-um",
        "-1",
        "--to-um",
        to_um,
        "--spacing-um",
        "1",
        "--per-class",
        per_class,
    ];
    args.extend_from_slice(extra);
    args.extend(["--out", out]);
    zfocus(&args)
}

fn robot_grid(out: &str, seed: &str) -> std::process::Output {
    let grid = [
        "--max-tilt-deg",
        "20",
        "--pose-step-deg",
        "10",
        "--yaw-deg",
        "0",
        "--depth-jitter-um",
        "0",
        "--seed",
        seed,
        "--json",
    ];
    sim_dataset(out, "robot-b", "1", "8", &grid)
}

#[test]
fn a_pose_database_has_grid_poses_fixed_yaw_and_depths_at_the_centres() {
    let dir = Scratch::new("sim-dataset-grid");
    let out = dir.join("data");
    let o = robot_grid(out.to_str().unwrap(), "11");
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(one_json_object(&o)["frames"], 24);
    let rows = rows(&out);
    assert_eq!(rows.len(), 24);
    let mut tilts = std::collections::BTreeSet::new();
    for r in &rows {
        let centre: f64 = r[2].parse().unwrap();
        let defocus: f64 = r[3].parse().unwrap();
        assert_eq!(defocus, centre, "{r:?}");
        for angle in [&r[4], &r[5]] {
            let a: f64 = angle.parse().unwrap();
            assert!([-20.0, -10.0, 0.0, 10.0, 20.0].contains(&a), "{r:?}");
            tilts.insert(angle.clone());
        }
        assert_eq!(r[6].parse::<f64>().unwrap(), 0.0, "{r:?}");
    }
    // 48 draws from 5 grid points: more than one point is used.
    assert!(tilts.len() >= 3, "{tilts:?}");

    // The same seed gives the same labels; another seed other poses.
    let again = dir.join("again");
    assert!(robot_grid(again.to_str().unwrap(), "11").status.success());
    assert_eq!(rows, self::rows(&again));
    let other = dir.join("other");
    assert!(robot_grid(other.to_str().unwrap(), "12").status.success());
    assert_ne!(rows, self::rows(&other));
}

#[test]
fn a_cycled_pose_database_covers_every_cell_in_every_class() {
    let dir = Scratch::new("sim-dataset-cycle");
    let out = dir.join("data");
    let cycle = [
        "--pose-step-deg",
        "10",
        "--pose-cycle",
        "--yaw-deg",
        "0",
        "--depth-jitter-um",
        "0",
    ];
    let o = sim_dataset(out.to_str().unwrap(), "robot-b", "0", "27", &cycle);
    assert!(o.status.success(), "{}", stderr(&o));
    let rows = rows(&out);
    assert_eq!(rows.len(), 54);
    for class in ["0", "1"] {
        let mut cells = std::collections::BTreeMap::new();
        for r in rows.iter().filter(|r| r[1] == class) {
            *cells.entry((r[4].clone(), r[5].clone())).or_insert(0) += 1;
        }
        // 5 x 5 cells, 27 images: every cell once, two of them twice.
        assert_eq!(cells.len(), 25, "class {class}: {cells:?}");
        assert_eq!(cells.values().filter(|&&c| c == 2).count(), 2, "{cells:?}");
        assert!(cells.values().all(|&c| c == 1 || c == 2), "{cells:?}");
    }
}

#[test]
fn a_narrow_jitter_keeps_depths_near_the_centres() {
    let dir = Scratch::new("sim-dataset-jitter");
    let out = dir.join("data");
    let o = sim_dataset(
        out.to_str().unwrap(),
        "robot-a",
        "1",
        "4",
        &["--depth-jitter-um", "0.2"],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    for r in rows(&out) {
        let centre: f64 = r[2].parse().unwrap();
        let defocus: f64 = r[3].parse().unwrap();
        assert!((defocus - centre).abs() <= 0.1, "{r:?}");
        // No --yaw-deg: yaw stays random; no --pose-step-deg: tilts are uniform.
        let yaw: f64 = r[6].parse().unwrap();
        assert!((0.0..360.0).contains(&yaw), "{r:?}");
    }
}

#[test]
fn bad_pose_database_options_name_the_flag() {
    let dir = Scratch::new("sim-dataset-errors");
    let out = dir.join("data");
    let out = out.to_str().unwrap();
    let base = [
        "sim",
        "dataset",
        "--from-um",
        "-1",
        "--to-um",
        "1",
        "--spacing-um",
        "1",
        "--per-class",
        "1",
        "--out",
        out,
    ];
    let cases: [(&[&str], &str); 5] = [
        (
            &["--scene", "robot-a", "--pose-step-deg", "7"],
            "--pose-step-deg",
        ),
        (
            &["--scene", "robot-a", "--depth-jitter-um", "2"],
            "--depth-jitter-um",
        ),
        (&["--scene", "pipette", "--yaw-deg", "0"], "--yaw-deg"),
        (
            &["--scene", "pipette", "--pose-step-deg", "10"],
            "--pose-step-deg",
        ),
        // --pose-cycle walks the grid that --pose-step-deg defines.
        (&["--scene", "robot-a", "--pose-cycle"], "--pose-step-deg"),
    ];
    for (extra, flag) in cases {
        let args: Vec<&str> = base.iter().chain(extra.iter()).copied().collect();
        let o = zfocus(&args);
        assert!(!o.status.success(), "{args:?}");
        assert!(stderr(&o).contains(flag), "{args:?}: {}", stderr(&o));
    }
    assert!(!std::path::Path::new(out).exists());
}
