//! `fault-campaign`: issue 17's fault campaign, in numbers. Not a test: it runs in real
//! time on the simulated rig (bounded: a few minutes) and prints a table.
//!
//! - **Lossy link**: relative piezo moves through the library's [`SerialStage`] over a
//!   link that corrupts and drops bytes, each followed by a status check; the truth is
//!   the controller's own state read inside the simulator (not over the link). Counts
//!   moves applied without being reported applied, moves applied twice, and unknown
//!   outcomes (and whether each was applied).
//! - **Interruption**: `zfocus stage --port PTY move --axis manipulator ...` as a child
//!   process, SIGINT or SIGTERM at a random time into the move; on the controller's
//!   clock: how long until the controller executed the stop (its target changed), and
//!   until the axis was at rest; the child's exit code.
//! - **Giving up**: a move whose wait runs out (`--timeout-s`) on a slow, lossy link must
//!   leave the axis at rest.
//! - **Bad input**: every file command on hostile files (see `bad_inputs`): exit code
//!   (101 is a panic), time (killed after 30 s is a hang), peak memory of the child.
//!
//! ```sh
//! bash scripts/fault-campaign.sh            # builds release, runs everything
//! ```

use std::path::{Path, PathBuf};
use std::process::{Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use nix::sys::signal::{kill, Signal};
use nix::unistd::Pid;
use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};
use zfocus::{Axis, LinkConfig, LinkError, SerialStage, Stage, StageError};
use zfocus_hil_sim::{FaultRates, LinkFaults, SimConfig, SimRig};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let flag = |name: &str, default: usize| -> usize {
        args.iter()
            .position(|a| a == name)
            .and_then(|i| args.get(i + 1))
            .and_then(|v| v.parse().ok())
            .unwrap_or(default)
    };
    let moves = flag("--moves", 1000);
    // The harsher neighbour link is slow (most frames need several tries).
    let neighbour_moves = flag("--neighbour-moves", 200);
    let interrupts = flag("--interrupts", 50);
    let give_ups = flag("--give-ups", 10);
    let zfocus = args
        .iter()
        .position(|a| a == "--zfocus")
        .and_then(|i| args.get(i + 1))
        .map(PathBuf::from)
        .unwrap_or_else(|| zfocus_bin(Path::new(".")));
    let work = std::env::temp_dir().join(format!("zfocus-campaign-{}", std::process::id()));
    std::fs::create_dir_all(&work).expect("work dir");

    println!("# zfocus fault campaign ({})", zfocus.display());
    println!();
    println!("## Lossy link: relative piezo moves with a status check after each");
    println!();
    println!("| link (per byte, each way) | moves | reported applied | applied, not reported applied | applied twice | unknown outcomes (applied / not) | status checks unanswered |");
    println!("| --- | --- | --- | --- | --- | --- | --- |");
    for (corrupt, drop, n) in [(0.02, 0.005, moves), (0.05, 0.02, neighbour_moves)] {
        if n == 0 {
            continue;
        }
        let r = lossy_moves(n, corrupt, drop, 17);
        println!(
            "| --corrupt {corrupt} --drop {drop} | {} | {} | {} | {} | {} ({} / {}) | {} |",
            r.moves,
            r.reported_applied,
            r.applied_unreported,
            r.applied_twice,
            r.unknown,
            r.unknown_applied,
            r.unknown - r.unknown_applied,
            r.status_unanswered
        );
    }

    println!();
    println!("## Interrupting a waiting manipulator move (`zfocus stage move`), random times");
    println!();
    println!("| link | runs | exit 130/143 | stop executed after the signal, ms (median / max) | at rest after the signal, ms (median / max) | message says acknowledged |");
    println!("| --- | --- | --- | --- | --- | --- |");
    for (name, rates) in [
        ("perfect", FaultRates::NONE),
        (
            "--corrupt 0.01 --drop 0.001",
            FaultRates {
                corrupt: 0.01,
                drop: 0.001,
                ..FaultRates::NONE
            },
        ),
    ] {
        let n = if rates.is_none() {
            interrupts
        } else {
            interrupts / 2
        };
        let r = interrupt_moves(&zfocus, n, rates, 23);
        println!(
            "| {name} | {} | {} | {:.1} / {:.1} | {:.1} / {:.1} | {} |",
            r.runs,
            r.exit_ok,
            median(&r.stop_ms),
            max(&r.stop_ms),
            median(&r.rest_ms),
            max(&r.rest_ms),
            r.acknowledged
        );
    }

    println!();
    println!("## A waiting move that gives up (`--timeout-s 0.5`) on a slow, lossy link");
    println!();
    let g = give_up_moves(&zfocus, give_ups, 29);
    println!("| runs | exit 1 | axis at rest 0.5 s after exit | message names the stop |");
    println!("| --- | --- | --- | --- |");
    println!(
        "| {} | {} | {} | {} |",
        g.runs, g.exit_failed, g.at_rest, g.stop_named
    );

    println!();
    println!("## Bad input");
    println!();
    println!("| case | command | exit | time, s | peak memory, MiB | verdict |");
    println!("| --- | --- | --- | --- | --- | --- |");
    let mut worst_mib = 0.0f64;
    let (mut panics, mut hangs) = (0, 0);
    for case in bad_inputs(&work) {
        let r = run_bounded(&zfocus, &case.args, Duration::from_secs(30));
        worst_mib = worst_mib.max(r.peak_mib);
        let verdict = match (r.timed_out, r.code) {
            (true, _) => {
                hangs += 1;
                "HANG"
            }
            (false, Some(101)) => {
                panics += 1;
                "PANIC"
            }
            (false, Some(0)) => "ok (accepted)",
            (false, Some(_)) => "ok (refused)",
            (false, None) => "KILLED",
        };
        println!(
            "| {} | `zfocus {}` | {} | {:.2} | {:.0} | {verdict} |",
            case.name,
            case.args.join(" "),
            r.code.map_or("-".to_owned(), |c| c.to_string()),
            r.seconds,
            r.peak_mib
        );
    }
    println!();
    println!(
        "bad input: {panics} panics, {hangs} hangs, peak memory {worst_mib:.0} MiB (budget 1024)"
    );
    let _ = std::fs::remove_dir_all(&work);
}

/// The `zfocus` binary beside this one (both built into the same target directory).
fn sibling_zfocus() -> PathBuf {
    let me = std::env::current_exe().expect("own path");
    me.with_file_name("zfocus")
}

#[derive(Default)]
struct LossyResult {
    moves: usize,
    reported_applied: usize,
    applied_unreported: usize,
    applied_twice: usize,
    unknown: usize,
    unknown_applied: usize,
    status_unanswered: usize,
}

fn piezo_target_nm(rig: &SimRig) -> i32 {
    let status = rig.controller_status().expect("controller status");
    status.axes[Axis::Piezo.index()].expect("piezo").target_nm
}

fn lossy_moves(n: usize, corrupt: f64, drop: f64, seed: u64) -> LossyResult {
    let rates = FaultRates {
        corrupt,
        drop,
        ..FaultRates::NONE
    };
    let rig = SimRig::spawn(SimConfig {
        seed,
        link_faults: LinkFaults::both(rates),
        ..SimConfig::default()
    })
    .expect("rig");
    let mut stage = open_retrying(rig.port_path());
    let mut r = LossyResult::default();
    let step_nm = 1000; // 1 um, alternating up and down around 50 um
    let _ = stage.move_to(Axis::Piezo, 50.0);
    std::thread::sleep(Duration::from_millis(50));
    for i in 0..n {
        let delta_nm = if i % 2 == 0 { step_nm } else { -step_nm };
        let before = piezo_target_nm(&rig);
        let result = stage.move_by(Axis::Piezo, f64::from(delta_nm) / 1000.0);
        // The controller handles every byte it will ever get within the resolve window.
        let after = piezo_target_nm(&rig);
        let applied = (after - before) / delta_nm;
        r.moves += 1;
        if applied >= 2 {
            r.applied_twice += 1;
        }
        match result {
            Ok(()) => r.reported_applied += 1,
            Err(StageError::OutcomeUnknown { .. }) => {
                r.unknown += 1;
                if applied >= 1 {
                    r.unknown_applied += 1;
                }
            }
            Err(_) if applied >= 1 => r.applied_unreported += 1,
            Err(_) => {}
        }
        // The status check a user (or script) would make; the watchdog may have fired
        // during an unknown outcome: clear it so the campaign goes on.
        match stage.status() {
            Ok(status) if !status.faults.is_empty() => {
                let _ = stage.clear_faults();
            }
            Ok(_) => {}
            Err(_) => r.status_unanswered += 1,
        }
    }
    r
}

/// Opens the link; on a lossy link even `Hello` may need a second attempt.
fn open_retrying(path: &str) -> SerialStage {
    let mut last = None;
    for _ in 0..20 {
        match zfocus::Link::open_with(path, LinkConfig::default()) {
            Ok(link) => return SerialStage::new(link),
            Err(e) => last = Some(e),
        }
    }
    panic!(
        "cannot open {path}: {:?}",
        last.map(|e: LinkError| e.to_string())
    );
}

#[derive(Default)]
struct InterruptResult {
    runs: usize,
    exit_ok: usize,
    acknowledged: usize,
    stop_ms: Vec<f64>,
    rest_ms: Vec<f64>,
}

fn manipulator(rig: &SimRig) -> zfocus_protocol::AxisStatus {
    rig.controller_status().expect("controller status").axes[Axis::Manipulator.index()]
        .expect("manipulator")
}

fn interrupt_moves(zfocus: &Path, n: usize, rates: FaultRates, seed: u64) -> InterruptResult {
    let rig = SimRig::spawn(SimConfig {
        seed,
        link_faults: LinkFaults::both(rates),
        ..SimConfig::default()
    })
    .expect("rig");
    let mut rng = SmallRng::seed_from_u64(seed);
    let mut r = InterruptResult::default();
    for i in 0..n {
        let to_um = if i % 2 == 0 { 24_000 } else { 1_000 };
        let child = Command::new(zfocus)
            .args([
                "stage",
                "--port",
                rig.port_path(),
                "move",
                "--axis",
                "manipulator",
                "--to-um",
                &to_um.to_string(),
            ])
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .expect("spawn zfocus");
        // Wait for the move to start on the controller, then a random time into it.
        let wait_start = Instant::now();
        while !manipulator(&rig).moving && wait_start.elapsed() < Duration::from_secs(5) {
            std::thread::sleep(Duration::from_millis(1));
        }
        std::thread::sleep(Duration::from_millis(rng.random_range(20..1500)));
        let signal = if i % 3 == 2 {
            Signal::SIGTERM
        } else {
            Signal::SIGINT
        };
        let t_signal = rig.now();
        kill(Pid::from_raw(child.id() as i32), signal).expect("signal the child");
        let mut stop_at = None;
        let mut rest_at = None;
        let poll_start = Instant::now();
        while rest_at.is_none() && poll_start.elapsed() < Duration::from_secs(10) {
            let m = manipulator(&rig);
            let now = rig.now();
            if stop_at.is_none() && (m.target_nm != to_um * 1000 || !m.moving) {
                stop_at = Some(now);
            }
            if !m.moving {
                rest_at = Some(now);
            }
            std::thread::sleep(Duration::from_micros(200));
        }
        let output = child.wait_with_output().expect("child exit");
        let stderr = String::from_utf8_lossy(&output.stderr);
        r.runs += 1;
        let expected = if signal == Signal::SIGINT { 130 } else { 143 };
        if output.status.code() == Some(expected) {
            r.exit_ok += 1;
        } else {
            eprintln!(
                "run {i}: {signal:?} gave exit {:?}: {}",
                output.status.code(),
                stderr.trim()
            );
        }
        if stderr.contains("acknowledged by the controller") {
            r.acknowledged += 1;
        }
        let ms = |t: Option<zfocus_firmware::Instant>| {
            t.map_or(f64::INFINITY, |t| {
                (t.as_micros() as f64 - t_signal.as_micros() as f64) / 1000.0
            })
        };
        r.stop_ms.push(ms(stop_at));
        r.rest_ms.push(ms(rest_at));
        // Faults (none expected) would block the next run.
        if !rig.controller_status().expect("status").faults.is_empty() {
            eprintln!("run {i}: faults latched: {stderr}");
        }
    }
    r
}

#[derive(Default)]
struct GiveUpResult {
    runs: usize,
    exit_failed: usize,
    at_rest: usize,
    stop_named: usize,
}

fn give_up_moves(zfocus: &Path, n: usize, seed: u64) -> GiveUpResult {
    let rig = SimRig::spawn(SimConfig {
        seed,
        link_faults: LinkFaults::both(FaultRates {
            delay: 0.05,
            max_delay_us: 20_000,
            drop: 0.005,
            ..FaultRates::NONE
        }),
        ..SimConfig::default()
    })
    .expect("rig");
    let mut r = GiveUpResult::default();
    for i in 0..n {
        let to_um = if i % 2 == 0 { 24_000 } else { 1_000 };
        let out = Command::new(zfocus)
            .args([
                "stage",
                "--port",
                rig.port_path(),
                "move",
                "--axis",
                "manipulator",
                "--to-um",
                &to_um.to_string(),
                "--timeout-s",
                "0.5",
            ])
            .output()
            .expect("run zfocus");
        r.runs += 1;
        if out.status.code() == Some(1) {
            r.exit_failed += 1;
        }
        let stderr = String::from_utf8_lossy(&out.stderr);
        if stderr.contains("stop of manipulator") {
            r.stop_named += 1;
        }
        std::thread::sleep(Duration::from_millis(500));
        let m = manipulator(&rig);
        if !m.moving {
            r.at_rest += 1;
        }
        if !rig.controller_status().expect("status").faults.is_empty() {
            let _ = Command::new(zfocus)
                .args(["stage", "--port", rig.port_path(), "clear-faults"])
                .output();
        }
    }
    r
}

struct BadCase {
    name: &'static str,
    args: Vec<String>,
}

/// The zfocus binary, for the set-up of the bad inputs.
fn zfocus_bin(_dir: &Path) -> PathBuf {
    std::env::var_os("ZFOCUS_BIN").map_or_else(sibling_zfocus, PathBuf::from)
}

/// Hostile inputs for the file commands, written into `dir`.
fn bad_inputs(dir: &Path) -> Vec<BadCase> {
    let p = |name: &str| dir.join(name).to_string_lossy().into_owned();
    let mut cases = Vec::new();
    let mut add = |name: &'static str, args: &[&str]| {
        cases.push(BadCase {
            name,
            args: args.iter().map(|s| s.to_string()).collect(),
        })
    };
    // A real model (a small calibration), then the same with 30 000 training points:
    // loading it would factor a 30 000 x 30 000 kernel (7.2 GB).
    let stack = p("stack.tif");
    let small = p("small-model.json");
    let made = Command::new(zfocus_bin(dir))
        .args([
            "sim",
            "stack",
            "--scene",
            "platform-a",
            "--z-from-um",
            "-2",
            "--z-to-um",
            "2",
        ])
        .args(["--step-um", "0.2", "--seed", "1", "--out", &stack])
        .output()
        .is_ok_and(|o| o.status.success())
        && Command::new(zfocus_bin(dir))
            .args(["calibrate", "--stack", &stack, "--out", &small])
            .output()
            .is_ok_and(|o| o.status.success());
    let huge = p("huge-model.json");
    if made {
        std::fs::write(&huge, inflate_model(&small, 30_000)).expect("write model");
    }
    // A TIFF of 60 000 pages sharing one strip.
    let pages = p("pages.tif");
    std::fs::write(&pages, shared_strip_tiff(60_000)).expect("write tiff");
    let garbage = p("garbage.tif");
    std::fs::write(&garbage, rand_bytes(4096, 3)).expect("write garbage");
    let truncated = p("truncated.json");
    let small_bytes = std::fs::read(&small).unwrap_or_default();
    std::fs::write(&truncated, &small_bytes[..small_bytes.len().min(200)]).expect("write");
    let fifo = p("fifo.tif");
    let _ = nix::unistd::mkfifo(fifo.as_str(), nix::sys::stat::Mode::S_IRWXU);
    let out = p("out.csv");
    add(
        "model claiming n = 30 000",
        &["analyze", "--model", &huge, &pages, "--out", &out],
    );
    add("60 000 pages, one strip", &["measure", "--json", &pages]);
    add(
        "60 000 pages, one strip",
        &["calibrate", "--stack", &pages, "--out", &p("m.json")],
    );
    add("random bytes as TIFF", &["measure", "--json", &garbage]);
    add(
        "truncated model",
        &["analyze", "--model", &truncated, &garbage, "--out", &out],
    );
    add("a fifo as input", &["measure", "--json", &fifo]);
    add("a device as input", &["measure", "--json", "/dev/zero"]);
    add(
        "a directory as model",
        &["analyze", "--model", dir.to_str().unwrap(), &pages],
    );
    add(
        "classify on random bytes",
        &["classify", "--model", "models/pipette-depth.onnx", &garbage],
    );
    add(
        "NaN in a number",
        &[
            "stage", "--sim", "move", "--axis", "piezo", "--to-um", "NaN",
        ],
    );
    add(
        "huge number",
        &[
            "stage", "--sim", "move", "--axis", "piezo", "--by-um", "1e308",
        ],
    );
    cases
}

/// The model in `path` with its training set repeated to `n` points.
fn inflate_model(path: &str, n: usize) -> String {
    let text = std::fs::read_to_string(path).expect("read model");
    let mut model: serde_json::Value = serde_json::from_str(&text).expect("model JSON");
    let training = &mut model["gp"]["training"];
    for key in ["inputs", "targets"] {
        let rows = training[key].as_array().expect("training rows").clone();
        training[key] = serde_json::Value::Array(rows.iter().cycle().take(n).cloned().collect());
    }
    model.to_string()
}

/// A little-endian TIFF whose `pages` IFDs all point at one 256x256 8-bit strip.
fn shared_strip_tiff(pages: u32) -> Vec<u8> {
    let (w, h) = (256u32, 256u32);
    let strip = w * h;
    let entries: u16 = 8;
    let ifd_len = 2 + u32::from(entries) * 12 + 4;
    let strip_at = 8u32;
    let first_ifd = strip_at + strip;
    let mut b = Vec::with_capacity((first_ifd + ifd_len * pages) as usize);
    b.extend_from_slice(b"II*\0");
    b.extend_from_slice(&first_ifd.to_le_bytes());
    b.extend(std::iter::repeat_n(128u8, strip as usize));
    for i in 0..pages {
        let at = first_ifd + i * ifd_len;
        b.extend_from_slice(&entries.to_le_bytes());
        let mut entry = |tag: u16, typ: u16, value: u32| {
            b.extend_from_slice(&tag.to_le_bytes());
            b.extend_from_slice(&typ.to_le_bytes());
            b.extend_from_slice(&1u32.to_le_bytes());
            b.extend_from_slice(&value.to_le_bytes());
        };
        entry(256, 4, w); // width
        entry(257, 4, h); // length
        entry(258, 3, 8); // bits per sample
        entry(259, 3, 1); // no compression
        entry(262, 3, 1); // black is zero
        entry(273, 4, strip_at); // strip offset
        entry(278, 4, h); // rows per strip
        entry(279, 4, strip); // strip byte count
        let next = if i + 1 == pages { 0 } else { at + ifd_len };
        b.extend_from_slice(&next.to_le_bytes());
    }
    b
}

fn rand_bytes(n: usize, seed: u64) -> Vec<u8> {
    let mut rng = SmallRng::seed_from_u64(seed);
    (0..n).map(|_| rng.random()).collect()
}

struct Bounded {
    code: Option<i32>,
    timed_out: bool,
    seconds: f64,
    peak_mib: f64,
}

/// Runs `zfocus args` with a time limit; peak memory from the child's rusage.
fn run_bounded(zfocus: &Path, args: &[String], limit: Duration) -> Bounded {
    let started = Instant::now();
    let mut child = Command::new(zfocus)
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("spawn zfocus");
    let pid = Pid::from_raw(child.id() as i32);
    let mut timed_out = false;
    let mut peak_kib = 0u64;
    let status: ExitStatus = loop {
        peak_kib = peak_kib.max(vm_hwm_kib(child.id()));
        if let Some(status) = child.try_wait().expect("wait") {
            break status;
        }
        if started.elapsed() > limit {
            timed_out = true;
            let _ = kill(pid, Signal::SIGKILL);
            break child.wait().expect("wait");
        }
        std::thread::sleep(Duration::from_millis(2));
    };
    Bounded {
        code: status.code(),
        timed_out,
        seconds: started.elapsed().as_secs_f64(),
        peak_mib: peak_kib as f64 / 1024.0,
    }
}

/// The child's peak resident set so far (`VmHWM` in /proc), KiB; 0 once it has exited.
fn vm_hwm_kib(pid: u32) -> u64 {
    std::fs::read_to_string(format!("/proc/{pid}/status"))
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1))
                .and_then(|v| v.parse().ok())
        })
        .unwrap_or(0)
}

fn median(v: &[f64]) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    if s.is_empty() {
        return f64::NAN;
    }
    s[s.len() / 2]
}

fn max(v: &[f64]) -> f64 {
    v.iter().copied().fold(f64::NEG_INFINITY, f64::max)
}
