//! Figures of the simulated rig (prints them; asserts nothing):
//! boot time, stepped-clock speed on a full-speed manipulator move, and the
//! request/reply round trip through the pty.
//!
//! `cargo bench -p zfocus-hil-sim --bench rig`

use std::io::{Read, Write};
use std::time::{Duration as WallDuration, Instant as WallInstant};

use zfocus_firmware::Duration;
use zfocus_hil_sim::{BootState, ClockMode, SimConfig, SimRig};
use zfocus_protocol::{encode, Axis, Command, FrameDecoder, Request, ToHost, MAX_FRAME_LEN};

fn main() {
    if let Err(e) = run() {
        eprintln!("bench failed: {e}");
        std::process::exit(1);
    }
}

fn run() -> Result<(), Box<dyn std::error::Error>> {
    // Boot: home + park in simulated time.
    let t = WallInstant::now();
    let rig = SimRig::spawn(SimConfig {
        clock: ClockMode::Stepped,
        boot: BootState::HomedAtMid,
        ..SimConfig::default()
    })?;
    let wall = t.elapsed();
    let truth = rig.truth();
    println!(
        "boot HomedAtMid: {:.3} s simulated ({} steps) in {:.1} ms wall ({:.0}x real time)",
        truth.now.as_micros() as f64 / 1e6,
        truth.steps.executed,
        wall.as_secs_f64() * 1e3,
        truth.now.as_micros() as f64 / 1e6 / wall.as_secs_f64()
    );

    let mut port = serialport::new(rig.port_path(), 115_200)
        .timeout(WallDuration::from_secs(1))
        .open()?;
    let mut decoder = FrameDecoder::<MAX_FRAME_LEN>::new();
    let mut seq = 0u16;
    let mut call = |port: &mut Box<dyn serialport::SerialPort>,
                    body: Command|
     -> Result<(), Box<dyn std::error::Error>> {
        seq = seq.wrapping_add(1);
        port.write_all(&encode(&Request { seq, body })?)?;
        let mut buf = [0u8; 256];
        loop {
            let n = port.read(&mut buf)?;
            for msg in decoder.feed::<ToHost>(&buf[..n]) {
                if let Ok(ToHost::Reply(r)) = msg {
                    if r.seq == seq {
                        return Ok(());
                    }
                }
            }
        }
    };

    // Stepped speed: a 12 mm move at 2.9 mm/s (300k step edges).
    call(
        &mut port,
        Command::SetSpeed {
            axis: Axis::Manipulator,
            nm_per_s: 2_900_000,
        },
    )?;
    call(
        &mut port,
        Command::MoveBy {
            axis: Axis::Manipulator,
            delta_nm: -12_000_000,
        },
    )?;
    let before = rig.truth();
    let t = WallInstant::now();
    for _ in 0..45 {
        rig.advance(Duration::from_millis(100));
        call(&mut port, Command::Heartbeat)?;
    }
    let wall = t.elapsed();
    let after = rig.truth();
    let steps = after.steps.executed - before.steps.executed;
    let sim_s = (after.now - before.now).as_micros() as f64 / 1e6;
    println!(
        "stepped full-speed move: {steps} steps, {sim_s:.2} s simulated in {:.1} ms wall ({:.0}x real time, {:.1} M step edges/s)",
        wall.as_secs_f64() * 1e3,
        sim_s / wall.as_secs_f64(),
        steps as f64 / wall.as_secs_f64() / 1e6
    );

    // Round trip, stepped clock (no time passes between requests).
    round_trips("stepped", &mut port, &mut call)?;
    drop(port);
    rig.shutdown();

    let rig = SimRig::spawn(SimConfig {
        boot: BootState::Fresh,
        ..SimConfig::default()
    })?;
    let mut port = serialport::new(rig.port_path(), 115_200)
        .timeout(WallDuration::from_secs(1))
        .open()?;
    round_trips("real-time", &mut port, &mut call)?;
    rig.shutdown();
    Ok(())
}

fn round_trips(
    label: &str,
    port: &mut Box<dyn serialport::SerialPort>,
    call: &mut impl FnMut(
        &mut Box<dyn serialport::SerialPort>,
        Command,
    ) -> Result<(), Box<dyn std::error::Error>>,
) -> Result<(), Box<dyn std::error::Error>> {
    for _ in 0..200 {
        call(port, Command::Heartbeat)?;
    }
    let mut us = Vec::with_capacity(10_000);
    for _ in 0..10_000 {
        let t = WallInstant::now();
        call(port, Command::Heartbeat)?;
        us.push(t.elapsed().as_secs_f64() * 1e6);
    }
    us.sort_by(f64::total_cmp);
    println!(
        "pty round trip ({label} clock, Heartbeat, 10k): median {:.1} us, p99 {:.1} us",
        us[us.len() / 2],
        us[us.len() * 99 / 100]
    );
    Ok(())
}
