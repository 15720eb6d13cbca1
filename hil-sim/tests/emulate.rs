//! The vendor emulators behind a real pseudo-terminal, on the stepped clock: what a host
//! driver sees of them (issue 22), alone or as a lab's composite rig (a PI E-709 on the
//! piezo and a Sutter manipulator on the z, each behind its own pty, on one plant).

use std::time::{Duration as WallDuration, Instant as WallInstant};

use serialport::SerialPort;
use zfocus_firmware::Duration;
use zfocus_hil_sim::emulate::DeviceKind;
use zfocus_hil_sim::{SimConfig, SimError, SimRig};

fn open(rig: &SimRig, baud: u32) -> Box<dyn SerialPort> {
    open_path(rig.port_path(), baud)
}

fn open_path(path: &str, baud: u32) -> Box<dyn SerialPort> {
    serialport::new(path, baud)
        .timeout(WallDuration::from_millis(5))
        .open()
        .expect("open the emulator's pty by path")
}

/// Writes `cmd`, lets `step` of device time pass at a time until `done` says the reply is
/// complete (at most `budget` steps), and returns the reply.
fn ask(
    rig: &SimRig,
    port: &mut dyn SerialPort,
    cmd: &[u8],
    step: Duration,
    done: impl Fn(&[u8]) -> bool,
) -> Vec<u8> {
    port.write_all(cmd).unwrap();
    port.flush().unwrap();
    // Let the rig thread read the bytes at the present time before time moves.
    std::thread::sleep(WallDuration::from_millis(2));
    let mut out = Vec::new();
    let mut buf = [0u8; 256];
    let deadline = WallInstant::now() + WallDuration::from_secs(20);
    while !done(&out) && WallInstant::now() < deadline {
        rig.advance(step);
        loop {
            match port.read(&mut buf) {
                Ok(0) => break,
                Ok(n) => out.extend_from_slice(&buf[..n]),
                Err(e) if e.kind() == std::io::ErrorKind::TimedOut => break,
                Err(e) => panic!("{e}"),
            }
        }
    }
    out
}

fn line(reply: &[u8]) -> bool {
    reply.ends_with(b"\n") && !reply.ends_with(b" \n")
}

#[test]
fn the_pi_emulator_answers_gcs_over_its_pty_and_moves_the_plant() {
    let rig = SimRig::emulate_kind(SimConfig::stepped(), DeviceKind::PiE709).unwrap();
    let mut port = open(&rig, 115_200);
    let ms = Duration::from_millis(1);
    let idn = ask(&rig, port.as_mut(), b"*IDN?\n", ms, line);
    assert!(String::from_utf8_lossy(&idn).contains("E-709"), "{idn:?}");
    // The servo is off at power-up: the move is refused, and ERR? says why.
    assert!(ask(&rig, port.as_mut(), b"MOV 1 42.5\nERR?\n", ms, line) == b"5\n");
    assert_eq!(rig.truth().dac_writes, 0, "nothing moved");
    let reply = ask(
        &rig,
        port.as_mut(),
        b"SVO 1 1\nMOV 1 42.5\nERR?\n",
        ms,
        line,
    );
    assert_eq!(reply, b"0\n");
    rig.advance(Duration::from_millis(30));
    let pos = ask(&rig, port.as_mut(), b"POS? 1\n", ms, line);
    let pos = String::from_utf8(pos).unwrap();
    let um: f64 = pos.trim().trim_start_matches("1=").parse().unwrap();
    assert!((um - 42.5).abs() < 0.02, "{pos}");
    assert!((rig.truth().piezo_nm - 42_500.0).abs() < 20.0);
    // Beyond the travel: refused with 7, the piezo stays.
    let reply = ask(&rig, port.as_mut(), b"MOV 1 150\nERR?\n", ms, line);
    assert_eq!(reply, b"7\n");
    rig.advance(Duration::from_millis(10));
    assert!((rig.truth().piezo_nm - 42_500.0).abs() < 20.0);
    // No zfocus controller behind this pty.
    assert!(matches!(
        rig.controller_status(),
        Err(SimError::NoController)
    ));
}

#[test]
fn the_mp285_emulator_takes_its_baud_time_and_answers_a_move_when_it_is_done() {
    let rig = SimRig::emulate_kind(SimConfig::stepped(), DeviceKind::Mp285).unwrap();
    let mut port = open(&rig, 9_600);
    let ms = Duration::from_millis(1);
    let start = rig.now();
    let reply = ask(&rig, port.as_mut(), b"c\r", ms, |r| r.len() >= 13);
    // 2 bytes in and 13 out at 9600 baud: 15.6 ms of device time at least.
    assert!((rig.now() - start).as_micros() >= 15_600);
    assert_eq!(reply.len(), 13);
    assert_eq!(reply[12], b'\r');
    let z = i32::from_le_bytes([reply[8], reply[9], reply[10], reply[11]]);
    let plant_z = rig.truth().manipulator_nm;
    // 25 microsteps per um; the plant's 40 nm steps are the device's.
    let target = z + 2_500; // +100 um
    let mut cmd = vec![b'm'];
    for v in [
        i32::from_le_bytes([reply[0], reply[1], reply[2], reply[3]]),
        i32::from_le_bytes([reply[4], reply[5], reply[6], reply[7]]),
        target,
    ] {
        cmd.extend_from_slice(&v.to_le_bytes());
    }
    cmd.push(b'\r');
    let start = rig.now();
    let done = ask(&rig, port.as_mut(), &cmd, Duration::from_millis(10), |r| {
        !r.is_empty()
    });
    assert_eq!(done, b"\r");
    // 100 um at the power-up 200 um/s: half a second, plus the 14-byte command.
    let took_us = (rig.now() - start).as_micros();
    assert!((500_000..560_000).contains(&took_us), "{took_us}");
    let moved = rig.truth().manipulator_nm - plant_z;
    assert!((moved - 100_000.0).abs() <= 40.0, "{moved}");
}

/// Little-endian i32 at `at` in a reply (0 if the reply is short).
fn le_i32(reply: &[u8], at: usize) -> i32 {
    reply
        .get(at..at + 4)
        .and_then(|b| b.try_into().ok())
        .map_or(0, i32::from_le_bytes)
}

/// `cmd`, the three counts little-endian, then `end` (a Sutter move frame).
fn move_frame(cmd: u8, p: [i32; 3], end: Option<u8>) -> Vec<u8> {
    let mut f = vec![cmd];
    for v in p {
        f.extend_from_slice(&v.to_le_bytes());
    }
    f.extend(end);
    f
}

/// The PI's `POS? 1` answer, um.
fn pi_position_um(rig: &SimRig, pi: &mut dyn SerialPort) -> f64 {
    let pos = ask(rig, pi, b"POS? 1\n", Duration::from_millis(1), line);
    let pos = String::from_utf8(pos).unwrap();
    pos.trim().trim_start_matches("1=").parse().unwrap()
}

#[test]
fn a_composite_rig_serves_the_pi_and_the_mp285_on_their_own_ptys_over_one_plant() {
    let rig = SimRig::emulate_kinds(
        SimConfig::stepped(),
        &[DeviceKind::PiE709, DeviceKind::Mp285],
    )
    .unwrap();
    let paths = rig.port_paths().to_vec();
    assert_eq!(paths.len(), 2);
    assert_eq!(rig.port_path(), paths[0], "the first pty is the PI's");
    assert_ne!(paths[0], paths[1]);
    let mut pi = open_path(&paths[0], 115_200);
    let mut mp = open_path(&paths[1], 9_600);
    let ms = Duration::from_millis(1);
    // Each pty reaches its own device.
    let idn = ask(&rig, pi.as_mut(), b"*IDN?\n", ms, line);
    assert!(String::from_utf8_lossy(&idn).contains("E-709"), "{idn:?}");
    let c = ask(&rig, mp.as_mut(), b"c\r", ms, |r| r.len() >= 13);
    assert_eq!(c.len(), 13);
    assert_eq!(
        le_i32(&c, 8),
        75_000,
        "Z at the plant's 3 mm, 25 microsteps per um"
    );
    let before = rig.truth();
    // Z +100 um on the MP-285 (half a second at 200 um/s); the PI moves meanwhile.
    let target = [le_i32(&c, 0), le_i32(&c, 4), le_i32(&c, 8) + 2_500];
    mp.write_all(&move_frame(b'm', target, Some(b'\r')))
        .unwrap();
    mp.flush().unwrap();
    let err = ask(&rig, pi.as_mut(), b"SVO 1 1\nMOV 1 42.5\nERR?\n", ms, line);
    assert_eq!(err, b"0\n");
    rig.advance(Duration::from_millis(30));
    let mid = rig.truth();
    assert!((mid.piezo_nm - 42_500.0).abs() < 20.0, "{}", mid.piezo_nm);
    let moved_nm = mid.manipulator_nm - before.manipulator_nm;
    assert!(
        moved_nm > 0.0 && moved_nm < 100_000.0,
        "under way: {moved_nm}"
    );
    let um = pi_position_um(&rig, pi.as_mut());
    assert!((um - 42.5).abs() < 0.02, "{um}");
    // The MP-285's CR, once its move is done.
    let done = ask(&rig, mp.as_mut(), b"", Duration::from_millis(10), |r| {
        !r.is_empty()
    });
    assert_eq!(done, b"\r");
    let after = rig.truth();
    let moved_nm = after.manipulator_nm - before.manipulator_nm;
    assert!((moved_nm - 100_000.0).abs() <= 40.0, "{moved_nm}");
    assert!(
        (after.piezo_nm - 42_500.0).abs() < 20.0,
        "{}",
        after.piezo_nm
    );
    // The link counters sum both lines: 6 + 24 + 7 bytes to the PI, 2 + 14 to the MP-285.
    let link = rig.link_stats().unwrap();
    assert_eq!(link.to_controller.bytes_in, 53);
    assert!(matches!(
        rig.controller_status(),
        Err(SimError::NoController)
    ));
}

#[test]
fn a_composite_rig_with_the_mpc200_first_keeps_the_order_of_its_ports() {
    let rig = SimRig::emulate_kinds(
        SimConfig::stepped(),
        &[DeviceKind::Mpc200, DeviceKind::PiE709],
    )
    .unwrap();
    let paths = rig.port_paths().to_vec();
    assert_eq!(paths.len(), 2);
    assert_eq!(rig.port_path(), paths[0], "the first pty is the MPC-200's");
    let mut mpc = open_path(&paths[0], 128_000);
    let mut pi = open_path(&paths[1], 115_200);
    let ms = Duration::from_millis(1);
    // `C`: the drive, then X, Y, Z (62.5 nm microsteps: the plant's 3 mm is 48000), CR.
    let c = ask(&rig, mpc.as_mut(), b"C", ms, |r| r.len() >= 14);
    assert_eq!(c.len(), 14);
    assert_eq!((c[0], le_i32(&c, 9), c[13]), (1, 48_000, b'\r'));
    let idn = ask(&rig, pi.as_mut(), b"*IDN?\n", ms, line);
    assert!(String::from_utf8_lossy(&idn).contains("E-709"), "{idn:?}");
    let before = rig.truth();
    // Z +100 um = 1600 microsteps, at the plant's top speed (about 35 ms).
    let target = [le_i32(&c, 1), le_i32(&c, 5), le_i32(&c, 9) + 1_600];
    mpc.write_all(&move_frame(b'M', target, None)).unwrap();
    mpc.flush().unwrap();
    let err = ask(&rig, pi.as_mut(), b"SVO 1 1\nMOV 1 17.25\nERR?\n", ms, line);
    assert_eq!(err, b"0\n");
    let done = ask(&rig, mpc.as_mut(), b"", ms, |r| !r.is_empty());
    assert_eq!(done, b"\r");
    rig.advance(Duration::from_millis(10));
    let after = rig.truth();
    assert_eq!(after.manipulator_nm - before.manipulator_nm, 100_000.0);
    assert!(
        (after.piezo_nm - 17_250.0).abs() < 20.0,
        "{}",
        after.piezo_nm
    );
    let um = pi_position_um(&rig, pi.as_mut());
    assert!((um - 17.25).abs() < 0.02, "{um}");
}
