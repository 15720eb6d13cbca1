//! Issue 17, as a user meets it on a real serial port (the simulated rig's pty, its
//! clock running in real time, the `zfocus` binary as a child process): Ctrl-C or
//! SIGTERM on a waiting move stops the axis before zfocus exits, a wait that runs out
//! stops it too, and a port that another process is reading gives a time-out that
//! names the reader instead of hanging. The assertions are on outcomes (exit codes,
//! messages, the controller's own status at exit), not on timings.

use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

use nix::sys::signal::{kill, Signal};
use nix::unistd::Pid;
use zfocus::Axis;
use zfocus_hil_sim::{SimConfig, SimRig};
use zfocus_protocol::AxisStatus;

fn manipulator(rig: &SimRig) -> AxisStatus {
    rig.controller_status().expect("controller status").axes[Axis::Manipulator.index()]
        .expect("manipulator")
}

fn spawn(args: &[&str]) -> Child {
    Command::new(env!("CARGO_BIN_EXE_zfocus"))
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn zfocus")
}

/// Waits for `child` for at most `limit`; a child still running then is killed and
/// the test fails (a hang is the defect under test).
fn finish_within(mut child: Child, limit: Duration, what: &str) -> Output {
    let start = Instant::now();
    while child.try_wait().expect("try_wait").is_none() {
        if start.elapsed() > limit {
            let _ = child.kill();
            let _ = child.wait();
            panic!("{what}: still running after {limit:?}");
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    child.wait_with_output().expect("output")
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// SIGINT (Ctrl-C) and SIGTERM on `stage move` while it waits for a 3.75 s manipulator
/// move: the process sends a stop, waits for the axis to come to rest, says so, and
/// exits 130 or 143; the controller's own status shows the axis at rest, short of the
/// target, the moment the process has exited (the watchdog would need 1 s more).
#[test]
fn a_signal_on_a_waiting_move_stops_the_axis_before_exit() {
    let sim = zfocus::sim::SimSession::spawn(SimConfig::default()).expect("rig");
    let rig = sim.rig();
    for (signal, code, name) in [
        (Signal::SIGINT, 130, "SIGINT (Ctrl-C)"),
        (Signal::SIGTERM, 143, "SIGTERM"),
    ] {
        let start_um = f64::from(manipulator(rig).position_nm) / 1000.0;
        let to_um = if start_um < 12_500.0 { 20_000 } else { 5_000 };
        let child = spawn(&[
            "stage",
            "--port",
            rig.port_path(),
            "move",
            "--axis",
            "manipulator",
            "--to-um",
            &to_um.to_string(),
        ]);
        let waited = Instant::now();
        while !manipulator(rig).moving {
            assert!(
                waited.elapsed() < Duration::from_secs(10),
                "the move never started"
            );
            std::thread::sleep(Duration::from_millis(2));
        }
        std::thread::sleep(Duration::from_millis(300));
        kill(Pid::from_raw(child.id() as i32), signal).expect("signal");
        let out = finish_within(child, Duration::from_secs(10), name);
        // Read the controller the moment the process is gone.
        let m = manipulator(rig);
        assert_eq!(out.status.code(), Some(code), "{}", stderr(&out));
        let e = stderr(&out);
        assert!(e.contains(&format!("interrupted by {name}")), "{name}: {e}");
        assert!(
            e.contains("stop of manipulator acknowledged by the controller"),
            "{name}: {e}"
        );
        assert!(!m.moving, "{name}: the manipulator still moves: {m:?}");
        let moved_um = (f64::from(m.position_nm) / 1000.0 - start_um).abs();
        let asked_um = (f64::from(to_um) - start_um).abs();
        assert!(
            moved_um > 100.0 && moved_um < asked_um - 1000.0,
            "{name}: moved {moved_um:.0} of {asked_um:.0} um"
        );
    }
    sim.shutdown();
}

/// A wait that runs out (`--timeout-s 0.4` on a 3.75 s move) fails with exit 1 and
/// stops what it started, and says both.
#[test]
fn a_wait_that_runs_out_stops_the_axis() {
    let sim = zfocus::sim::SimSession::spawn(SimConfig::default()).expect("rig");
    let rig = sim.rig();
    let child = spawn(&[
        "stage",
        "--port",
        rig.port_path(),
        "move",
        "--axis",
        "manipulator",
        "--to-um",
        "20000",
        "--timeout-s",
        "0.4",
    ]);
    let out = finish_within(child, Duration::from_secs(15), "stage move --timeout-s 0.4");
    let m = manipulator(rig);
    let e = stderr(&out);
    assert_eq!(out.status.code(), Some(1), "{e}");
    assert!(e.contains("still moving after 0.4 s"), "{e}");
    assert!(
        e.contains("stop of manipulator acknowledged by the controller"),
        "{e}"
    );
    assert!(!m.moving, "the manipulator still moves: {m:?}");
    assert!(m.position_nm < 18_000_000, "{m:?}");
    sim.shutdown();
}

/// Another process reading the same port takes the controller's replies: `stage
/// status` times out with that reason (naming the reader) instead of hanging.
#[test]
fn a_port_someone_else_reads_times_out_with_the_reason() {
    /// Ends the reader however the test ends (a failed assertion included).
    struct Reader(Child);
    impl Drop for Reader {
        fn drop(&mut self) {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
    let sim = zfocus::sim::SimSession::spawn(SimConfig::default()).expect("rig");
    let rig = sim.rig();
    let reader = Reader(
        Command::new("cat")
            .arg(rig.port_path())
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("cat"),
    );
    std::thread::sleep(Duration::from_millis(200));
    let mut named = 0;
    for _ in 0..3 {
        let out = finish_within(
            spawn(&["stage", "--port", rig.port_path(), "status"]),
            Duration::from_secs(20),
            "stage status beside a second reader",
        );
        let e = stderr(&out);
        // The reader may lose a race for a reply now and then; when it wins one, the
        // answer is a time-out that names it.
        if out.status.success() {
            continue;
        }
        assert_eq!(out.status.code(), Some(1), "{e}");
        assert!(
            e.contains(&format!(
                "cat (pid {}) also has {}",
                reader.0.id(),
                rig.port_path()
            )),
            "{e}"
        );
        named += 1;
    }
    assert!(named >= 1, "the second reader never took a reply in 3 runs");
    drop(reader);
    // With the reader gone the same command works.
    let out = finish_within(
        spawn(&["stage", "--port", rig.port_path(), "status"]),
        Duration::from_secs(20),
        "stage status alone",
    );
    assert!(out.status.success(), "{}", stderr(&out));
    sim.shutdown();
}
