//! Issue 17 ("Safe by default"), files and inputs, as a user meets them: outputs that
//! exist are refused without --force, an output naming an input is refused even with
//! it, an interrupted run leaves no half-written file, a data set never mixes with an
//! old one; fifos, oversized models and TIFFs are refused without blocking or
//! allocating; non-UTF-8 paths with --json do not panic; single PNG and TIFF frames are
//! read where the README says they are.

use std::ffi::OsStr;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use serde_json::Value;

use crate::support::{one_json_object, stderr, zfocus, Scratch};

/// The names in `dir`, sorted.
fn names(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .expect("list folder")
        .map(|e| e.expect("entry").file_name().to_string_lossy().into_owned())
        .collect();
    v.sort();
    v
}

/// Temporary outputs (`.NAME.XXXX.tmp`) left in `dir`.
fn leftovers(dir: &Path) -> Vec<String> {
    names(dir)
        .into_iter()
        .filter(|n| n.starts_with('.') && n.ends_with(".tmp"))
        .collect()
}

/// A 9-frame simulated stack (`stack.tif` + `stack.csv`, -2..2 um) and a GPR model
/// calibrated on it (`model.json`), made once for the whole test binary.
fn fixture() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir =
            std::env::temp_dir().join(format!("zfocus-safety-{}-fixture", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("fixture folder");
        let stack = dir.join("stack.tif").display().to_string();
        let o = zfocus(&[
            "sim",
            "stack",
            "--scene",
            "platform-a",
            "--z-from-um",
            "-2",
            "--z-to-um",
            "2",
            "--step-um",
            "0.5",
            "--out",
            &stack,
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
        let model = dir.join("model.json").display().to_string();
        let o = zfocus(&[
            "calibrate",
            "--stack",
            &stack,
            "--folds",
            "0",
            "--starts",
            "1",
            "--out",
            &model,
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
        dir
    })
}

/// Copies the fixture's `names` into `dir`; returns `dir`'s path of each.
fn copy_fixture(dir: &Scratch, files: &[&str]) -> Vec<String> {
    files
        .iter()
        .map(|f| {
            std::fs::copy(fixture().join(f), dir.join(f)).expect("copy fixture");
            dir.path(f)
        })
        .collect()
}

/// The error message of a `--json` run.
fn json_error(o: &Output) -> String {
    one_json_object(o)["error"]
        .as_str()
        .expect("an error message")
        .to_owned()
}

#[test]
fn issue_17_analyze_never_writes_over_its_own_input_even_with_force() {
    let dir = Scratch::new("safety-analyze-input");
    let f = copy_fixture(&dir, &["stack.tif", "stack.csv", "model.json"]);
    let before = std::fs::read(&f[0]).unwrap();
    for force in [false, true] {
        let mut args = vec!["analyze", "--model", &f[2], &f[0], "--out", &f[0], "--json"];
        if force {
            args.push("--force");
        }
        let o = zfocus(&args);
        assert_eq!(o.status.code(), Some(2), "force {force}");
        let e = json_error(&o);
        assert!(
            e.starts_with(&format!("{} is also an input of this command", f[0]))
                && e.contains("choose another name")
                && e.contains("--force never replaces an input"),
            "{e}"
        );
    }
    // The sidecar beside the stack is an input too, and so is the model.
    for out in [&f[1], &f[2]] {
        let o = zfocus(&[
            "analyze", "--model", &f[2], &f[0], "--out", out, "--force", "--json",
        ]);
        assert_eq!(o.status.code(), Some(2));
        assert!(json_error(&o).contains("is also an input"), "{out}");
    }
    assert_eq!(
        std::fs::read(&f[0]).unwrap(),
        before,
        "the stack was changed"
    );
    assert_eq!(
        std::fs::read(&f[1]).unwrap(),
        std::fs::read(fixture().join("stack.csv")).unwrap()
    );
    assert!(leftovers(&dir).is_empty(), "{:?}", names(&dir));
}

#[test]
fn issue_17_an_existing_output_is_replaced_only_with_force() {
    let dir = Scratch::new("safety-analyze-exists");
    let f = copy_fixture(&dir, &["stack.tif", "stack.csv", "model.json"]);
    let out = dir.path("depth.csv");
    std::fs::write(&out, b"my notes\n").unwrap();
    let o = zfocus(&["analyze", "--model", &f[2], &f[0], "--out", &out]);
    assert_eq!(o.status.code(), Some(2));
    assert_eq!(
        stderr(&o).trim(),
        format!("error: {out} already exists: pass --force to replace it, or choose another name")
    );
    assert_eq!(std::fs::read(&out).unwrap(), b"my notes\n");
    // The report's plots too, before anything is written.
    let report = dir.join("report");
    std::fs::create_dir(&report).unwrap();
    std::fs::write(report.join("depth_vs_time.svg"), b"<svg/>").unwrap();
    let new_out = dir.path("new.csv");
    let o = zfocus(&[
        "analyze",
        "--model",
        &f[2],
        &f[0],
        "--out",
        &new_out,
        "--report",
        &report.display().to_string(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        stderr(&o).contains("depth_vs_time.svg already exists: pass --force"),
        "{}",
        stderr(&o)
    );
    assert!(
        !Path::new(&new_out).exists(),
        "the CSV was written before the refusal"
    );
    // With --force: replaced, whole.
    let o = zfocus(&["analyze", "--model", &f[2], &f[0], "--out", &out, "--force"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let text = std::fs::read_to_string(&out).unwrap();
    assert!(text.starts_with("frame,time_s,depth_um,sigma_um"), "{text}");
    assert_eq!(text.lines().count(), 1 + 9);
    assert!(leftovers(&dir).is_empty(), "{:?}", names(&dir));
}

#[test]
fn issue_17_calibrate_fuse_and_sim_stack_refuse_their_inputs_and_siblings() {
    let dir = Scratch::new("safety-siblings");
    let f = copy_fixture(&dir, &["stack.tif", "stack.csv"]);
    let csv_before = std::fs::read(&f[1]).unwrap();
    // calibrate --stack s.tif --out s.csv: the depths it reads.
    let o = zfocus(&[
        "calibrate",
        "--stack",
        &f[0],
        "--out",
        &f[1],
        "--force",
        "--json",
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(json_error(&o).starts_with(&format!("{} is also an input", f[1])));
    // fuse --input X --out X.
    let o = zfocus(&["fuse", "--input", &f[1], "--out", &f[1], "--force"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        stderr(&o).contains("is also an input of this command"),
        "{}",
        stderr(&o)
    );
    assert_eq!(std::fs::read(&f[1]).unwrap(), csv_before);
    // sim stack --out X.tif would also write X.csv beside it.
    let x = dir.path("x.tif");
    std::fs::write(dir.join("x.csv"), b"keep me").unwrap();
    let o = zfocus(&[
        "sim",
        "stack",
        "--scene",
        "platform-a",
        "--z-from-um",
        "0",
        "--z-to-um",
        "1",
        "--step-um",
        "0.5",
        "--out",
        &x,
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert_eq!(
        stderr(&o).trim(),
        format!(
            "error: {} already exists: pass --force to replace it, or choose another name",
            dir.path("x.csv")
        )
    );
    assert!(!Path::new(&x).exists());
    assert_eq!(std::fs::read(dir.join("x.csv")).unwrap(), b"keep me");
    // A model may not be written over the model set it is filed in.
    let set = dir.path("set.json");
    let o = zfocus(&[
        "calibrate",
        "--stack",
        &f[0],
        "--pose",
        "p0",
        "--add-to",
        &set,
        "--out",
        &set,
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(!Path::new(&set).exists());
    assert!(leftovers(&dir).is_empty(), "{:?}", names(&dir));
}

fn dataset(out: &str, per_class: &str, force: bool) -> Output {
    let mut args = vec![
        "sim",
        "dataset",
        "--scene",
        "platform-a",
        "--from-um",
        "-1",
        "--to-um",
        "1",
        "--spacing-um",
        "1",
        "--per-class",
        per_class,
        "--out",
        out,
    ];
    if force {
        args.push("--force");
    }
    zfocus(&args)
}

#[test]
fn issue_17_sim_dataset_never_mixes_two_data_sets() {
    let dir = Scratch::new("safety-dataset");
    let out = dir.path("data");
    let o = dataset(&out, "2", false);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(names(&dir.join("data")).len(), 3 * 2 + 1);
    let first = std::fs::read(dir.join("data/labels.csv")).unwrap();
    // Again, without --force: refused, nothing touched.
    let o = dataset(&out, "1", false);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stderr(&o).contains(&format!("{out} already exists: pass --force")),
        "{}",
        stderr(&o)
    );
    assert_eq!(std::fs::read(dir.join("data/labels.csv")).unwrap(), first);
    // With --force: the old set is replaced whole (3 labels, 3 images, no stale c*_1.png).
    let o = dataset(&out, "1", true);
    assert!(o.status.success(), "{}", stderr(&o));
    let now = names(&dir.join("data"));
    assert_eq!(
        now,
        vec!["c00_0000.png", "c01_0000.png", "c02_0000.png", "labels.csv"]
    );
    let labels = std::fs::read_to_string(dir.join("data/labels.csv")).unwrap();
    assert_eq!(labels.lines().count(), 1 + 3);
    // A folder holding anything else is not replaced, even with --force.
    std::fs::write(dir.join("data/notes.txt"), b"mine").unwrap();
    let o = dataset(&out, "1", true);
    assert_eq!(o.status.code(), Some(1));
    let e = stderr(&o);
    assert!(
        e.contains("notes.txt, which this command does not write") && e.contains("choose another"),
        "{e}"
    );
    assert_eq!(std::fs::read(dir.join("data/notes.txt")).unwrap(), b"mine");
    assert_eq!(names(&dir), vec!["data"], "a temporary folder was left");
}

#[test]
fn issue_17_demo_refuses_an_earlier_report_before_starting() {
    let dir = Scratch::new("safety-demo");
    std::fs::write(dir.join("summary.json"), b"{}").unwrap();
    let started = Instant::now();
    let o = zfocus(&[
        "demo",
        "--out",
        &dir.path(""),
        "--model",
        "../models/pipette-depth.onnx",
        "--json",
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(json_error(&o).contains("summary.json already exists: pass --force"));
    assert!(
        started.elapsed() < Duration::from_secs(10),
        "it ran before refusing"
    );
    assert_eq!(std::fs::read(dir.join("summary.json")).unwrap(), b"{}");
}

#[test]
fn issue_17_an_interrupted_sim_stack_leaves_nothing_behind() {
    let dir = Scratch::new("safety-interrupt");
    let out = dir.path("long.tif");
    let mut child = Command::new(env!("CARGO_BIN_EXE_zfocus"))
        .args([
            "sim",
            "stack",
            "--scene",
            "platform-a",
            "--z-from-um",
            "-3",
            "--z-to-um",
            "3",
            "--step-um",
            "0.001",
            "--out",
            &out,
        ])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .expect("start zfocus");
    // Wait until the temporary files exist, then interrupt.
    let deadline = Instant::now() + Duration::from_secs(60);
    while leftovers(&dir).len() < 2 {
        assert!(
            Instant::now() < deadline,
            "no temporary output appeared: {:?}",
            names(&dir)
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    let pid = child.id().to_string();
    let killed = Command::new("kill")
        .args(["-TERM", &pid])
        .status()
        .expect("kill");
    assert!(killed.success());
    let status = child.wait().expect("wait");
    assert_eq!(status.code(), Some(143));
    assert_eq!(
        names(&dir),
        Vec::<String>::new(),
        "an interrupted run left files"
    );
}

#[test]
fn issue_17_a_fifo_is_refused_without_blocking() {
    let dir = Scratch::new("safety-fifo");
    let fifo = dir.path("frames.tif");
    let made = Command::new("mkfifo").arg(&fifo).status().expect("mkfifo");
    assert!(made.success());
    let f = copy_fixture(&dir, &["model.json", "stack.tif"]);
    let expect = |o: &Output, path: &str| {
        let e = stderr(o);
        assert!(
            e.contains(&format!(
                "{path} is a fifo (named pipe), not a regular file"
            )),
            "{e}"
        );
    };
    let started = Instant::now();
    let o = zfocus(&["measure", &fifo]);
    assert_eq!(o.status.code(), Some(1));
    expect(&o, &fifo);
    let o = zfocus(&[
        "analyze",
        "--model",
        &f[0],
        &fifo,
        "--out",
        &dir.path("d.csv"),
    ]);
    assert_eq!(o.status.code(), Some(1));
    expect(&o, &fifo);
    let o = zfocus(&[
        "analyze",
        "--model",
        &fifo,
        &f[1],
        "--out",
        &dir.path("d.csv"),
    ]);
    assert_eq!(o.status.code(), Some(1));
    expect(&o, &fifo);
    assert!(
        started.elapsed() < Duration::from_secs(20),
        "a read blocked"
    );
    assert!(!dir.join("d.csv").exists());
}

#[test]
fn issue_17_a_model_claiming_30000_training_points_is_refused_before_allocating() {
    let dir = Scratch::new("safety-big-model");
    let f = copy_fixture(&dir, &["model.json", "stack.tif", "stack.csv"]);
    let mut v: Value = serde_json::from_str(&std::fs::read_to_string(&f[0]).unwrap()).unwrap();
    let training = &mut v["gp"]["training"];
    let row = training["inputs"][0].clone();
    let target = training["targets"][0].clone();
    training["inputs"] = Value::Array(vec![row; 30_000]);
    training["targets"] = Value::Array(vec![target; 30_000]);
    let big = dir.path("big.json");
    std::fs::write(&big, serde_json::to_string(&v).unwrap()).unwrap();
    let started = Instant::now();
    let o = zfocus(&[
        "analyze",
        "--model",
        &big,
        &f[1],
        "--out",
        &dir.path("d.csv"),
        "--json",
    ]);
    assert_eq!(o.status.code(), Some(1));
    let e = json_error(&o);
    assert!(
        e.contains("30000 training samples; at most 5000 are loaded")
            && e.contains("the budget is 768 MiB"),
        "{e}"
    );
    assert!(started.elapsed() < Duration::from_secs(20));
}

/// A little-endian TIFF of `pages` 256x256 8-bit pages that all share one strip.
fn shared_strip_tiff(pages: usize) -> Vec<u8> {
    let (w, h) = (256u32, 256u32);
    let strip = (w * h) as usize;
    let mut b = Vec::with_capacity(8 + strip + pages * 126);
    b.extend_from_slice(b"II*\0");
    b.extend_from_slice(&((8 + strip) as u32).to_le_bytes());
    b.extend((0..strip).map(|i| (i % 251) as u8));
    let entry = |b: &mut Vec<u8>, tag: u16, kind: u16, value: u32| {
        b.extend_from_slice(&tag.to_le_bytes());
        b.extend_from_slice(&kind.to_le_bytes());
        b.extend_from_slice(&1u32.to_le_bytes());
        if kind == 3 {
            b.extend_from_slice(&(value as u16).to_le_bytes());
            b.extend_from_slice(&[0, 0]);
        } else {
            b.extend_from_slice(&value.to_le_bytes());
        }
    };
    for p in 0..pages {
        let tags: [(u16, u16, u32); 9] = [
            (256, 4, w),
            (257, 4, h),
            (258, 3, 8),
            (259, 3, 1),
            (262, 3, 1),
            (273, 4, 8),
            (277, 3, 1),
            (278, 4, h),
            (279, 4, strip as u32),
        ];
        b.extend_from_slice(&(tags.len() as u16).to_le_bytes());
        for (tag, kind, value) in tags {
            entry(&mut b, tag, kind, value);
        }
        let next = if p + 1 < pages { b.len() + 4 } else { 0 };
        b.extend_from_slice(&(next as u32).to_le_bytes());
    }
    b
}

#[test]
fn issue_17_a_tiff_of_60000_pages_sharing_one_strip_is_refused() {
    let dir = Scratch::new("safety-big-tiff");
    let f = copy_fixture(&dir, &["model.json"]);
    let tif = dir.path("pages.tif");
    std::fs::write(&tif, shared_strip_tiff(60_000)).unwrap();
    assert!(std::fs::metadata(&tif).unwrap().len() < 8_000_000);
    let o = zfocus(&[
        "analyze",
        "--model",
        &f[0],
        &tif,
        "--out",
        &dir.path("d.csv"),
        "--json",
    ]);
    assert_eq!(o.status.code(), Some(1));
    let e = json_error(&o);
    assert_eq!(
        e,
        format!(
            "{tif}: 60000 frames of this size need 3750 MiB, more than the 768 MiB zfocus holds \
             at once (zfocus::infile::MEMORY_BUDGET_BYTES): split the stack or crop it"
        )
    );
    assert!(!dir.join("d.csv").exists());
    // `measure` streams frame by frame, so memory is no limit there; the file is refused
    // at its second page, whose pixels are the first's, instead of measuring 60 000
    // copies of one strip for a minute (the fault campaign's "hang").
    let o = zfocus(&["measure", "--json", &tif]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    let e = json_error(&o);
    assert!(
        e.contains("frame 1")
            && e.contains("is page 0's")
            && e.contains("the pages of a stack never share pixels"),
        "{e}"
    );
}

#[test]
fn issue_17_non_utf8_paths_with_json_do_not_panic() {
    use std::os::unix::ffi::OsStrExt as _;
    let dir = Scratch::new("safety-utf8");
    let f = copy_fixture(&dir, &["stack.tif", "stack.csv"]);
    let model = dir.join(OsStr::from_bytes(b"model-\xff.json"));
    let o = Command::new(env!("CARGO_BIN_EXE_zfocus"))
        .args([
            OsStr::new("calibrate"),
            OsStr::new("--stack"),
            OsStr::new(&f[0]),
        ])
        .args(["--folds", "0", "--starts", "1", "--json", "--out"])
        .arg(&model)
        .output()
        .expect("run zfocus");
    assert!(o.status.success(), "{}", stderr(&o));
    let v = one_json_object(&o);
    assert_eq!(v["model"].as_str().unwrap(), model.to_string_lossy());
    assert!(v["model"].as_str().unwrap().contains('\u{fffd}'));
    assert!(v["note"].as_str().unwrap().starts_with("not UTF-8"), "{v}");
    assert!(model.exists());
    // analyze and fuse, reading and writing such paths.
    let out = dir.join(OsStr::from_bytes(b"depth-\xfe.csv"));
    let o = Command::new(env!("CARGO_BIN_EXE_zfocus"))
        .arg("analyze")
        .arg("--model")
        .arg(&model)
        .arg(&f[0])
        .arg("--out")
        .arg(&out)
        .arg("--json")
        .output()
        .expect("run zfocus");
    assert!(o.status.success(), "{}", stderr(&o));
    let v = one_json_object(&o);
    assert_eq!(v["frames"], 9);
    assert!(v["paths_not_utf8"].as_array().unwrap().len() >= 2, "{v}");
}

#[test]
fn issue_17_the_readme_measure_example_reads_a_single_png_and_a_single_tiff() {
    let dir = Scratch::new("safety-single");
    for name in ["frame.png", "frame.tif"] {
        let path = dir.path(name);
        let o = zfocus(&[
            "sim",
            "frame",
            "--scene",
            "platform-a",
            "--defocus-um",
            "0.5",
            "--out",
            &path,
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
        let o = zfocus(&["measure", "--roi", "64,64,128,128", "--json", &path]);
        assert!(o.status.success(), "{name}: {}", stderr(&o));
        let v = one_json_object(&o);
        let frames = v["frames"].as_array().unwrap();
        assert_eq!(frames.len(), 1, "{name}");
        assert_eq!(frames[0]["index"], 0);
        assert!(frames[0]["laplacian_variance"].as_f64().unwrap() > 0.0);
    }
    // The same frame, whatever the container: identical measures.
    let m = |name: &str| {
        one_json_object(&zfocus(&["measure", "--json", &dir.path(name)]))["frames"][0]["tenengrad"]
            .as_f64()
            .unwrap()
    };
    assert_eq!(m("frame.png"), m("frame.tif"));
    // A file that is neither says so.
    let txt = dir.path("notes.tif");
    std::fs::write(&txt, b"hello, not an image").unwrap();
    let o = zfocus(&["measure", &txt]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stderr(&o).contains("neither a TIFF nor a PNG image"),
        "{}",
        stderr(&o)
    );
    // analyze on a single PNG, with a model from the fixture (whole 256x256 frames).
    let model = fixture().join("model.json").display().to_string();
    let o = zfocus(&[
        "analyze",
        "--model",
        &model,
        &dir.path("frame.png"),
        "--out",
        &dir.path("d.csv"),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(
        std::fs::read_to_string(dir.join("d.csv"))
            .unwrap()
            .lines()
            .count(),
        2
    );
}

#[test]
fn issue_17_measure_entropy_maps_need_force_to_replace() {
    let dir = Scratch::new("safety-maps");
    let f = copy_fixture(&dir, &["stack.tif"]);
    let maps = dir.path("maps");
    let o = zfocus(&[
        "measure",
        "--entropy-map",
        &maps,
        "--roi",
        "0,0,32,32",
        &f[0],
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let first = std::fs::read(dir.join("maps/stack-0000.png")).unwrap();
    let o = zfocus(&[
        "measure",
        "--entropy-map",
        &maps,
        "--roi",
        "0,0,16,16",
        &f[0],
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stderr(&o).contains("stack-0000.png already exists: pass --force"),
        "{}",
        stderr(&o)
    );
    assert_eq!(
        std::fs::read(dir.join("maps/stack-0000.png")).unwrap(),
        first
    );
    let o = zfocus(&[
        "measure",
        "--entropy-map",
        &maps,
        "--roi",
        "0,0,16,16",
        "--force",
        &f[0],
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let img = image::open(dir.join("maps/stack-0000.png")).unwrap();
    assert_eq!((img.width(), img.height()), (16, 16));
}
