//! The two-process rig, measured (issue 19's targets): a real-time simulated rig with its
//! camera served as a GigE Vision camera on loopback, in this process; `zfocus track
//! --port PTY --camera gige --lock` in another, joined to it only by the pty and the
//! stream. Prints the lock's true RMS residual (from the rig's truth, sampled every 5 ms
//! beside the run), what `track` reported (estimated residual, latency, stream
//! counters) and what the camera served.
//!
//! ```sh
//! cargo build --release --features genicam -p zfocus
//! cargo run --release --features genicam -p zfocus --example two_process_rig -- \
//!     --fps 100 --duration-s 60 --pixel-format Mono16 --model m.json --seed 3
//! ```
//! (`m.json`: `zfocus calibrate --sim --scene platform-a --features
//! entropy,laplacian_variance,modified_laplacian,tenengrad --out m.json`.)

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use zfocus::sim::{SimConfig, SimSession, Trajectory};
use zfocus::Stage as _;
use zfocus_hil_sim::gige::{GigeConfig, GigeServer};

fn arg(args: &[String], name: &str, default: &str) -> String {
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .cloned()
        .unwrap_or_else(|| default.to_owned())
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let fps = arg(&args, "--fps", "100");
    let duration = arg(&args, "--duration-s", "60");
    let format = arg(&args, "--pixel-format", "Mono16");
    let model = arg(&args, "--model", "m.json");
    let seed: u64 = arg(&args, "--seed", "3").parse()?;
    let amplitude: f64 = arg(&args, "--amplitude-um", "0.5").parse()?;
    let period: f64 = arg(&args, "--period-s", "5").parse()?;
    let exe = std::env::current_exe()?;
    let zfocus = exe
        .parent()
        .and_then(|p| p.parent())
        .map(|p| p.join("zfocus"))
        .ok_or_else(|| anyhow::anyhow!("cannot find the zfocus binary beside {}", exe.display()))?;

    let object = Trajectory::sine(0.0, amplitude, period)?;
    let sim = SimSession::spawn(SimConfig {
        seed,
        ..SimConfig::default()
    })?;
    {
        let mut stage = sim.stage()?;
        stage.move_to(zfocus::Axis::Piezo, 50.0)?;
        stage.wait_settled(zfocus::AxisSelect::One(zfocus::Axis::Piezo), 5.0)?;
    }
    let server = GigeServer::start(
        sim.rig().clock(),
        GigeConfig {
            scene: zfocus::sim::Scene::by_name("platform-a")?,
            object: object.clone(),
            seed,
            interface: "127.0.0.1".into(),
            serial: "BENCH".into(),
            sensor_px: None,
        },
    )?;
    let camera = format!("gige:{}", server.id());
    let mut child = Command::new(&zfocus)
        .args([
            "track",
            "--port",
            sim.port_path(),
            "--camera",
            &camera,
            "--model",
            &model,
            "--fps",
            &fps,
            "--duration-s",
            &duration,
            "--pixel-format",
            &format,
            "--lock",
            "--json",
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()?;
    let t0 = Instant::now();
    let mut samples = Vec::new();
    while child.try_wait()?.is_none() {
        if let Ok(truth) = sim.rig().try_truth() {
            let t_s = server.started().elapsed().as_secs_f64();
            samples.push((
                t0.elapsed().as_secs_f64(),
                truth.piezo_nm / 1000.0 + object.z_um(t_s) - 50.0,
            ));
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    let out = child.wait_with_output()?;
    if !out.status.success() {
        anyhow::bail!("track failed: {}", String::from_utf8_lossy(&out.stderr));
    }
    let v: serde_json::Value = serde_json::from_slice(&out.stdout)?;
    let run_s = v["wall_s"].as_f64().unwrap_or(0.0);
    let end_s = samples.last().map_or(0.0, |s| s.0);
    let during: Vec<f64> = samples
        .iter()
        .filter(|(t, _)| *t > end_s - run_s + 0.5 && *t < end_s - 0.3)
        .map(|(_, d)| *d)
        .collect();
    let rms = (during.iter().map(|d| d * d).sum::<f64>() / during.len().max(1) as f64).sqrt();
    println!(
        "{}",
        serde_json::json!({
            "true_rms_residual_um": rms,
            "truth_samples": during.len(),
            "track": v,
            "served_frames": server.counters().frames(),
            "served_not_rendered": server.counters().failed(),
            "render_ms": server.counters().mean_render_s() * 1e3,
        })
    );
    drop(server);
    sim.shutdown();
    Ok(())
}
