//! A telemetry client of `zfocus serve` that measures what a viewer gets: frames
//! received against frames sent (by their indices), the latency from each frame's
//! exposure to its arrival (the service and this client share the host's wall clock),
//! and the live frames per second.
//!
//! ```text
//! zfocus serve --sim --model M.json &              # prints http://127.0.0.1:8470/
//! cargo run --example serve_telemetry -- 127.0.0.1:8470 30
//! ```
//! Prints one JSON object: frames, missed, latency median / p99 / max (ms), live frames/s,
//! lock losses and frames out of Locked after the first Locked, and the events seen.

use std::net::TcpStream;
use std::time::{Duration, Instant, SystemTime};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let (Some(address), seconds) = (args.get(1), args.get(2)) else {
        return Err("usage: serve_telemetry ADDRESS:PORT [SECONDS]".into());
    };
    let seconds: f64 = seconds.map_or(Ok(30.0), |s| s.parse())?;
    if !(seconds.is_finite() && seconds > 0.0) {
        return Err("SECONDS must be a positive number".into());
    }
    let stream = TcpStream::connect(address)?;
    stream.set_read_timeout(Some(Duration::from_secs(5)))?;
    let url = format!("ws://{address}/api/telemetry?frames=10");
    let (mut ws, _) = tungstenite::client(url, stream)?;
    let start = Instant::now();
    let (mut first, mut last) = (None::<u64>, 0u64);
    let (mut received, mut live) = (0u64, 0u64);
    let mut latency_ms = Vec::new();
    let mut loop_ms = Vec::new();
    let (mut locked_once, mut losses, mut out_of_lock) = (false, 0u64, 0u64);
    let mut last_lock = String::new();
    let mut events = Vec::new();
    while start.elapsed().as_secs_f64() < seconds {
        match ws.read()? {
            tungstenite::Message::Text(t) => {
                let now = SystemTime::now()
                    .duration_since(SystemTime::UNIX_EPOCH)?
                    .as_secs_f64()
                    * 1e3;
                let v: serde_json::Value = serde_json::from_str(t.as_str())?;
                if v["type"] == "event" {
                    events.push(format!("{}: {}", v["event"], v["detail"]));
                    continue;
                }
                if v["type"] != "frame" {
                    continue;
                }
                let lock = v["lock"].as_str().unwrap_or("").to_owned();
                if lock == "Locked" {
                    locked_once = true;
                } else if locked_once {
                    out_of_lock += 1;
                }
                if lock == "Lost" && last_lock != "Lost" {
                    losses += 1;
                }
                last_lock = lock;
                let index = v["frame"].as_u64().ok_or("a frame without an index")?;
                first.get_or_insert(index);
                last = index;
                received += 1;
                if let Some(l) = v["loop_ms"].as_f64() {
                    loop_ms.push(l);
                }
                if let Some(exposed) = v["exposed_unix_ms"].as_f64() {
                    latency_ms.push(now - exposed);
                }
            }
            tungstenite::Message::Binary(_) => live += 1,
            _ => {}
        }
    }
    let sent = first.map_or(0, |f| last - f + 1);
    latency_ms.sort_by(f64::total_cmp);
    let q = |p: f64| {
        latency_ms
            .get(((latency_ms.len() as f64 - 1.0) * p).round() as usize)
            .copied()
            .unwrap_or(f64::NAN)
    };
    loop_ms.sort_by(f64::total_cmp);
    let loop_median = loop_ms.get(loop_ms.len() / 2).copied().unwrap_or(f64::NAN);
    let elapsed = start.elapsed().as_secs_f64();
    println!(
        "{}",
        serde_json::json!({
            "seconds": elapsed,
            "frames_sent": sent,
            "frames_received": received,
            "missed": sent.saturating_sub(received),
            "frames_per_s": received as f64 / elapsed,
            "latency_ms_median": q(0.5),
            "latency_ms_p99": q(0.99),
            "latency_ms_max": q(1.0),
            "live_frames_per_s": live as f64 / elapsed,
            "loop_ms_median": loop_median,
            "lock_losses": losses,
            "frames_out_of_lock_after_locking": out_of_lock,
            "events": events,
        })
    );
    Ok(())
}
