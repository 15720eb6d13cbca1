//! `zfocus serve --sim` (issue 21) as another process, driven over its HTTP API and its
//! telemetry WebSocket as a script or the live view would: every endpoint, the control
//! rules, refusals that move nothing, files never replaced, and a clean end on SIGTERM.
//!
//! The service paces its stepped rig by the wall clock (50 frames/s); the assertions are
//! on the rig's state and on counts, never on wall-clock durations.

use std::io::{BufRead as _, BufReader, Read as _, Write as _};
use std::net::TcpStream;
use std::process::{Child, ChildStdout, Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::{json, Value};

use crate::support::{track_model_file, Scratch};

/// A running `zfocus serve`, ended (SIGKILL) if a test fails before it stops it.
pub(crate) struct Service {
    child: Child,
    address: String,
    _stdout: BufReader<ChildStdout>,
}

impl Service {
    /// `serve --sim` on a platform with the shared tracking model, and `extra`.
    fn start(extra: &[&str]) -> Service {
        let model = track_model_file().display().to_string();
        Service::launch(&[&["--model", &model], extra].concat())
    }

    /// `serve --sim --listen 127.0.0.1:0` and `args`.
    fn launch(args: &[&str]) -> Service {
        Service::spawn(&[&["--sim", "--listen", "127.0.0.1:0"], args].concat())
    }

    /// `serve` and `args`, once it prints its address.
    pub(crate) fn spawn(args: &[&str]) -> Service {
        let mut child = Command::new(env!("CARGO_BIN_EXE_zfocus"))
            .arg("serve")
            .args(args)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("start zfocus serve");
        let mut stdout = BufReader::new(child.stdout.take().expect("stdout"));
        let mut line = String::new();
        stdout
            .read_line(&mut line)
            .expect("the service's first line");
        let address = line
            .trim()
            .strip_prefix("http://")
            .and_then(|s| s.strip_suffix('/'))
            .unwrap_or_else(|| panic!("not an address: {line:?}"))
            .to_owned();
        Service {
            child,
            address,
            _stdout: stdout,
        }
    }

    /// One request; the status and the JSON answer.
    pub(crate) fn call(
        &self,
        method: &str,
        path: &str,
        headers: &[(&str, &str)],
        body: &str,
    ) -> (u16, Value) {
        let (status, text) = http(&self.address, method, path, headers, body);
        let v = serde_json::from_str(&text).unwrap_or(Value::String(text));
        (status, v)
    }

    pub(crate) fn get(&self, path: &str) -> (u16, Value) {
        self.call("GET", path, &[], "")
    }

    pub(crate) fn post(&self, path: &str, key: Option<&str>, body: Value) -> (u16, Value) {
        let headers: Vec<(&str, &str)> = key.map(|k| ("x-zfocus-control", k)).into_iter().collect();
        self.call("POST", path, &headers, &body.to_string())
    }

    pub(crate) fn piezo(&self) -> (f64, f64) {
        let (code, s) = self.get("/api/status");
        assert_eq!(code, 200, "{s}");
        let p = s["axes"]
            .as_array()
            .expect("axes")
            .iter()
            .find(|a| a["axis"] == "piezo")
            .expect("piezo")
            .clone();
        (
            p["position_um"].as_f64().expect("position"),
            p["target_um"].as_f64().expect("target"),
        )
    }

    pub(crate) fn telemetry(&self, query: &str) -> tungstenite::WebSocket<TcpStream> {
        let stream = TcpStream::connect(&self.address).expect("connect");
        stream
            .set_read_timeout(Some(Duration::from_secs(10)))
            .expect("timeout");
        let url = format!("ws://{}/api/telemetry{query}", self.address);
        let (ws, _) = tungstenite::client(url, stream).expect("the telemetry WebSocket");
        ws
    }

    /// Sends SIGTERM and waits for the exit; the exit code and stderr.
    pub(crate) fn terminate(mut self) -> (Option<i32>, String) {
        let pid = nix::unistd::Pid::from_raw(self.child.id() as i32);
        nix::sys::signal::kill(pid, nix::sys::signal::Signal::SIGTERM).expect("SIGTERM");
        let deadline = Instant::now() + Duration::from_secs(20);
        let status = loop {
            if let Some(s) = self.child.try_wait().expect("wait") {
                break s;
            }
            assert!(Instant::now() < deadline, "serve did not end on SIGTERM");
            std::thread::sleep(Duration::from_millis(20));
        };
        let mut err = String::new();
        if let Some(mut e) = self.child.stderr.take() {
            let _ = e.read_to_string(&mut err);
        }
        (status.code(), err)
    }
}

impl Drop for Service {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// A minimal HTTP/1.1 exchange (one request per connection).
fn http(
    address: &str,
    method: &str,
    path: &str,
    headers: &[(&str, &str)],
    body: &str,
) -> (u16, String) {
    let mut s = TcpStream::connect(address).expect("connect");
    s.set_read_timeout(Some(Duration::from_secs(60)))
        .expect("timeout");
    let mut request = format!(
        "{method} {path} HTTP/1.1\r\nHost: {address}\r\nConnection: close\r\nContent-Type: application/json\r\nContent-Length: {}\r\n",
        body.len()
    );
    for (k, v) in headers {
        request.push_str(&format!("{k}: {v}\r\n"));
    }
    request.push_str("\r\n");
    request.push_str(body);
    s.write_all(request.as_bytes()).expect("send");
    // Up to the end of the head, then the body by its length (a server may keep the
    // connection open), or to the end of the stream.
    let mut raw = Vec::new();
    let mut byte = [0u8; 1];
    while !raw.ends_with(b"\r\n\r\n") {
        if s.read(&mut byte).expect("read") == 0 {
            break;
        }
        raw.push(byte[0]);
    }
    let head = String::from_utf8_lossy(&raw).into_owned();
    let status: u16 = head
        .split_whitespace()
        .nth(1)
        .and_then(|c| c.parse().ok())
        .unwrap_or_else(|| panic!("no status line in {head:?}"));
    let lower = head.to_ascii_lowercase();
    let length = lower
        .lines()
        .find_map(|l| l.strip_prefix("content-length:"))
        .and_then(|n| n.trim().parse::<usize>().ok());
    let mut body = Vec::new();
    match length {
        Some(n) => {
            body.resize(n, 0);
            s.read_exact(&mut body).expect("the body");
        }
        None => {
            s.read_to_end(&mut body).expect("the body");
        }
    }
    let body = String::from_utf8_lossy(&body).into_owned();
    let body = if lower.contains("transfer-encoding: chunked") {
        dechunk(&body)
    } else {
        body
    };
    (status, body)
}

fn dechunk(mut s: &str) -> String {
    let mut out = String::new();
    while let Some((size, rest)) = s.split_once("\r\n") {
        let n = usize::from_str_radix(size.trim(), 16).unwrap_or(0);
        if n == 0 || rest.len() < n {
            break;
        }
        out.push_str(&rest[..n]);
        s = rest[n..].trim_start_matches("\r\n");
    }
    out
}

/// Reads telemetry until `until` holds for a frame message or `max` frames passed; the
/// frames read.
pub(crate) fn frames_until(
    ws: &mut tungstenite::WebSocket<TcpStream>,
    max: usize,
    mut until: impl FnMut(&Value) -> bool,
) -> Vec<Value> {
    let mut out = Vec::new();
    while out.len() < max {
        if let tungstenite::Message::Text(t) = ws.read().expect("telemetry") {
            let v: Value = serde_json::from_str(t.as_str()).expect("telemetry JSON");
            if v["type"] == "frame" {
                let done = until(&v);
                out.push(v);
                if done {
                    break;
                }
            }
        }
    }
    out
}

/// The next `n` frames' telemetry, and how many live frames came with them (each checked:
/// "ZF", at most 256 px a side, as many pixels as it says).
fn frames_and_live(ws: &mut tungstenite::WebSocket<TcpStream>, n: usize) -> (Vec<Value>, usize) {
    let mut binary = 0;
    let mut frames = Vec::new();
    while frames.len() < n {
        match ws.read().expect("telemetry") {
            tungstenite::Message::Text(t) => {
                let v: Value = serde_json::from_str(t.as_str()).expect("JSON");
                if v["type"] == "frame" {
                    frames.push(v);
                }
            }
            tungstenite::Message::Binary(b) => {
                assert_eq!(&b[..2], b"ZF");
                let (w, h) = (
                    u16::from_le_bytes([b[2], b[3]]),
                    u16::from_le_bytes([b[4], b[5]]),
                );
                assert_eq!(b.len(), 10 + usize::from(w) * usize::from(h));
                assert!(w > 0 && w <= 256 && h > 0 && h <= 256, "{w} x {h}");
                binary += 1;
            }
            _ => {}
        }
    }
    (frames, binary)
}

/// The whole API against one service: reads, control, refusals that move nothing, a
/// move, the lock to Locked through the telemetry, an autofocus run, stop, the model's
/// files, and SIGTERM.
#[test]
fn serve_answers_every_endpoint_and_refuses_without_effect() {
    let scratch = Scratch::new("serve");
    let svc = Service::start(&["--seed", "3"]);

    // Reads need no control.
    let (code, info) = svc.get("/api/info");
    assert_eq!(code, 200, "{info}");
    assert_eq!(info["sim"], true);
    assert!(
        info["rig"]["axes"].as_array().is_some_and(|a| a.len() == 2),
        "{info}"
    );
    let (code, status) = svc.get("/api/status");
    assert_eq!(code, 200, "{status}");
    assert_eq!(status["lock"], "Idle", "{status}");
    let (p0, _) = svc.piezo();
    assert!((p0 - 50.0).abs() < 0.01, "piezo at {p0}");

    // Acting needs control; the page and unknown paths are served.
    let (code, page) = svc.call("GET", "/", &[], "");
    assert_eq!(code, 200);
    assert!(page
        .as_str()
        .is_some_and(|p| p.contains("zfocus") && p.contains("/api/telemetry")));
    let (code, e) = svc.get("/api/nothing");
    assert_eq!(code, 404, "{e}");
    let (code, e) = svc.post("/api/move", None, json!({"axis": "piezo", "to_um": 52.0}));
    assert_eq!(code, 409, "{e}");
    assert!(e["error"].as_str().unwrap().contains("take control"), "{e}");
    let (code, c) = svc.post("/api/control", None, json!({"name": "test script"}));
    assert_eq!(code, 200, "{c}");
    let key = c["control"].as_str().expect("a key").to_owned();
    let (code, e) = svc.post("/api/control", None, json!({"name": "another"}));
    assert_eq!(code, 409, "{e}");
    assert!(e["error"].as_str().unwrap().contains("test script"), "{e}");
    let (code, e) = svc.post(
        "/api/move",
        Some("not-the-key"),
        json!({"axis": "piezo", "to_um": 52.0}),
    );
    assert_eq!(code, 409, "{e}");

    // Bad requests: 400 with the reason; beyond the soft limits: the controller's 422.
    let k = Some(key.as_str());
    for (body, why) in [
        (
            json!({"axis": "piezo", "to_um": 52.0, "speed": 3}),
            "unknown field",
        ),
        (json!({"axis": "z", "to_um": 52.0}), "piezo or manipulator"),
        (json!({"axis": "piezo"}), "exactly one"),
        (
            json!({"axis": "piezo", "to_um": 52.0, "by_um": 1.0}),
            "exactly one",
        ),
        (json!({"axis": "piezo", "to_um": "52"}), "invalid type"),
    ] {
        let (code, e) = svc.post("/api/move", k, body.clone());
        assert_eq!(code, 400, "{body}: {e}");
        assert!(e["error"].as_str().unwrap().contains(why), "{body}: {e}");
    }
    let (code, e) = svc.call(
        "POST",
        "/api/move",
        &[("x-zfocus-control", &key)],
        "{\"axis\": \"piezo\", \"to_um\": ",
    );
    assert_eq!(code, 400, "{e}");
    let (code, e) = svc.post("/api/move", k, json!({"axis": "piezo", "to_um": 500.0}));
    assert_eq!(code, 422, "{e}");
    let (code, e) = svc.post("/api/autofocus", k, json!({"strategy": "fastest"}));
    assert_eq!(code, 400, "{e}");
    assert!(e["error"].as_str().unwrap().contains("single-shot"), "{e}");
    let (p, t) = svc.piezo();
    assert!(
        (p - 50.0).abs() < 0.01 && (t - 50.0).abs() < 0.01,
        "moved: {p} -> {t}"
    );

    // A move, then back.
    let (code, s) = svc.post("/api/move", k, json!({"axis": "piezo", "to_um": 51.0}));
    assert_eq!(code, 200, "{s}");
    let (_, t) = svc.piezo();
    assert!((t - 51.0).abs() < 0.001, "target {t}");
    let (code, _) = svc.post("/api/move", k, json!({"axis": "piezo", "to_um": 50.0}));
    assert_eq!(code, 200);

    // Telemetry: frame messages with the fields the view plots, live frames as binary.
    let mut ws = svc.telemetry("?frames=10");
    let (frames, binary) = frames_and_live(&mut ws, 60);
    assert!(
        binary >= 3,
        "{binary} live frames in 60 telemetry frames at 10 Hz of 50"
    );
    let indices: Vec<u64> = frames
        .iter()
        .map(|f| f["frame"].as_u64().unwrap())
        .collect();
    assert!(
        indices.windows(2).all(|w| w[1] == w[0] + 1),
        "a frame was skipped: {indices:?}"
    );
    for f in &frames {
        assert!(f["raw_um"].as_f64().is_some_and(|r| r.abs() < 0.3), "{f}");
        assert!(f["truth_um"].as_f64().is_some_and(|r| r.abs() < 0.3), "{f}");
        assert_eq!(f["lock"], "Idle");
        // The model's four measures; the score is its Laplacian variance.
        let m = f["measures"].as_object().expect("measures");
        assert_eq!(m.len(), 4, "{f}");
        assert_eq!(m["laplacian_variance"], f["score"], "{f}");
    }
    // The achieved rate, once the loop has run a while.
    let fps = frames.last().unwrap()["fps"].as_f64().expect("fps");
    // (A debug build on a busy machine falls behind the 50 asked; never ahead.)
    assert!(fps > 5.0 && fps <= 55.0, "{fps} frames/s");

    // The calibration curve: the training frames by depth, each measure's values, and
    // the live frames' measures lie within the curve's range near focus.
    let (code, curve) = svc.get("/api/model/curve");
    assert_eq!(code, 200, "{curve}");
    let depths: Vec<f64> = curve["depth_um"]
        .as_array()
        .expect("depths")
        .iter()
        .map(|d| d.as_f64().unwrap())
        .collect();
    assert!(depths.len() >= 100, "{} calibration frames", depths.len());
    assert!(depths.windows(2).all(|w| w[0] <= w[1]), "not by depth");
    assert!(
        depths[0] <= -2.9 && depths[depths.len() - 1] >= 2.9,
        "{depths:?}"
    );
    let lap: Vec<f64> = curve["values"]["laplacian_variance"]
        .as_array()
        .expect("values")
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    assert_eq!(lap.len(), depths.len());
    // A live frame sits on the curve: its measure near the training frames' at its depth.
    let live = &frames[0];
    let (live_lap, live_truth) = (
        live["measures"]["laplacian_variance"].as_f64().unwrap(),
        live["truth_um"].as_f64().unwrap(),
    );
    let near: Vec<f64> = depths
        .iter()
        .zip(&lap)
        .filter(|(d, _)| (*d - live_truth).abs() <= 0.1)
        .map(|(_, v)| *v)
        .collect();
    assert!(!near.is_empty(), "no calibration frame near {live_truth}");
    let curve_lap = near.iter().sum::<f64>() / near.len() as f64;
    assert!(
        (live_lap / curve_lap - 1.0).abs() < 0.25,
        "a frame at {live_truth:+.3} um scores {live_lap}, the curve {curve_lap} there"
    );

    // The lock: Locked within 100 frames, the true residual small after it.
    let (code, s) = svc.post("/api/lock", k, json!({"on": true, "target_um": 0.0}));
    assert_eq!(code, 200, "{s}");
    let seen = frames_until(&mut ws, 100, |f| f["lock"] == "Locked");
    assert_eq!(
        seen.last().unwrap()["lock"],
        "Locked",
        "not locked after {} frames",
        seen.len()
    );
    let after = frames_until(&mut ws, 50, |_| false);
    for f in &after {
        assert_eq!(f["lock"], "Locked", "{f}");
        assert!(f["truth_um"].as_f64().unwrap().abs() < 0.1, "{f}");
        assert!(f["residual_um"].as_f64().is_some(), "{f}");
    }
    let (_, status) = svc.get("/api/status");
    assert_eq!(status["lock"], "Locked", "{status}");
    let (code, _) = svc.post("/api/lock", k, json!({"on": false}));
    assert_eq!(code, 200);

    // Autofocus from 2 um off: converged, and the truth agrees.
    let (code, _) = svc.post("/api/move", k, json!({"axis": "piezo", "to_um": 52.0}));
    assert_eq!(code, 200);
    let (code, out) = svc.post("/api/autofocus", k, json!({"strategy": "single-shot"}));
    assert_eq!(code, 200, "{out}");
    assert_eq!(out["converged"], true, "{out}");
    // The truth of the frames after it (this camera reports truth per frame).
    let mut fresh = svc.telemetry("");
    for f in frames_until(&mut fresh, 5, |_| false) {
        assert!(
            f["truth_um"].as_f64().unwrap().abs() < 0.1,
            "after autofocus: {f}"
        );
    }

    // A lock that cannot see where focus is: engaged 13 um off (outside the model's
    // +-3 um), it moves the piezo at most its 10 um travel budget, reports Lost with the
    // reason and holds there; it never claims Locked. Released, it locks again from focus.
    let (code, _) = svc.post("/api/move", k, json!({"axis": "piezo", "to_um": 63.0}));
    assert_eq!(code, 200);
    let mut watch = svc.telemetry("");
    let (code, _) = svc.post("/api/lock", k, json!({"on": true, "target_um": 0.0}));
    assert_eq!(code, 200);
    let mut lost_event = None;
    let mut seen = Vec::new();
    while seen.len() < 300 {
        let tungstenite::Message::Text(t) = watch.read().expect("telemetry") else {
            continue;
        };
        let v: Value = serde_json::from_str(t.as_str()).expect("JSON");
        if v["type"] == "event" && v["event"] == "FocusLost" {
            lost_event = Some(v);
        } else if v["type"] == "frame" {
            let lost = v["lock"] == "Lost";
            seen.push(v);
            if lost && lost_event.is_some() {
                break;
            }
        }
    }
    let lost_event = lost_event.expect("a FocusLost event");
    assert!(
        lost_event["detail"].as_str().unwrap().contains("Travel"),
        "{lost_event}"
    );
    assert!(
        seen.iter().all(|f| f["lock"] != "Locked"),
        "claimed Locked 13 um off"
    );
    let last = seen.last().unwrap();
    assert_eq!(last["lost_reason"], "travel", "{last}");
    for f in frames_until(&mut watch, 25, |_| false) {
        assert_eq!(f["lock"], "Lost", "{f}");
    }
    let (_, status) = svc.get("/api/status");
    assert_eq!(status["lock"], "Lost", "{status}");
    assert_eq!(status["lost_reason"], "travel", "{status}");
    let (p, t) = svc.piezo();
    assert!(
        (52.9..=63.0).contains(&p) && (p - t).abs() < 0.01,
        "the piezo at {p} (target {t}): beyond the 10 um budget, or still moving"
    );
    let (code, _) = svc.post("/api/lock", k, json!({"on": false}));
    assert_eq!(code, 200);
    let (code, _) = svc.post("/api/move", k, json!({"axis": "piezo", "to_um": 50.0}));
    assert_eq!(code, 200);
    let (code, _) = svc.post("/api/lock", k, json!({"on": true, "target_um": 0.0}));
    assert_eq!(code, 200);
    let relock = frames_until(&mut watch, 100, |f| f["lock"] == "Locked");
    assert_eq!(
        relock.last().unwrap()["lock"],
        "Locked",
        "no lock from focus"
    );
    let (code, _) = svc.post("/api/lock", k, json!({"on": false}));
    assert_eq!(code, 200);
    drop(watch);

    // Stop: anyone may; the lock is released and the axes at rest.
    let (code, _) = svc.post("/api/lock", k, json!({"on": true, "target_um": 0.0}));
    assert_eq!(code, 200);
    let (code, s) = svc.post("/api/stop", None, json!({}));
    assert_eq!(code, 200, "{s}");
    let (_, status) = svc.get("/api/status");
    assert_eq!(status["lock"], "Idle", "{status}");
    assert!(
        status["axes"]
            .as_array()
            .unwrap()
            .iter()
            .all(|a| a["moving"] == false),
        "{status}"
    );

    // The model: saved to a new file; never over an existing one.
    let saved = scratch.path("model.json");
    let (code, s) = svc.post("/api/model/save", k, json!({"path": saved}));
    assert_eq!(code, 200, "{s}");
    let first = std::fs::read(&saved).expect("saved");
    assert!(first.len() > 100);
    std::fs::write(&saved, b"mine").unwrap();
    let (code, e) = svc.post("/api/model/save", k, json!({"path": saved}));
    assert_eq!(code, 422, "{e}");
    assert_eq!(
        std::fs::read(&saved).unwrap(),
        b"mine",
        "an existing file was replaced"
    );
    let (code, e) = svc.post("/api/model/load", k, json!({"path": saved}));
    assert_eq!(code, 422, "{e}");
    let good = scratch.path("good.json");
    std::fs::write(&good, &first).unwrap();
    let (code, s) = svc.post("/api/model/load", k, json!({"path": good}));
    assert_eq!(code, 200, "{s}");

    // A calibration sweep about focus (the piezo back at 50 um, the object in focus):
    // refused while the lock is engaged or with a bad range; then a new model, in use.
    let (code, _) = svc.post("/api/lock", k, json!({"on": true, "target_um": 0.0}));
    assert_eq!(code, 200);
    let (code, e) = svc.post("/api/calibrate", k, json!({}));
    assert_eq!(code, 409, "{e}");
    let (code, _) = svc.post("/api/lock", k, json!({"on": false}));
    assert_eq!(code, 200);
    let (code, _) = svc.post("/api/move", k, json!({"axis": "piezo", "to_um": 50.0}));
    assert_eq!(code, 200);
    for bad in [
        json!({"half_range_um": 0.0}),
        json!({"step_um": 0.0001}),
        json!({"half_range_um": 10.0, "step_um": 0.001}),
    ] {
        let (code, e) = svc.post("/api/calibrate", k, bad.clone());
        assert_eq!(code, 400, "{bad}: {e}");
    }
    let (code, cal) = svc.post(
        "/api/calibrate",
        k,
        json!({"half_range_um": 2.0, "step_um": 0.04}),
    );
    assert_eq!(code, 200, "{cal}");
    assert_eq!(cal["frames"], 101, "{cal}");
    // 101 frames, 4 measures: the cross-validated error is 0.03-0.10 um depending on the
    // frames' noise (which frames of the run the sweep gets); what counts is the depth
    // the model gives in use, checked against the truth below.
    assert!(
        cal["cv_rmse_um"].as_f64().is_some_and(|r| r < 0.15),
        "{cal}"
    );
    let (p, t) = svc.piezo();
    assert!(
        (p - 50.0).abs() < 0.01 && (t - 50.0).abs() < 0.001,
        "not back at the centre: {p} -> {t}"
    );
    let mut after = svc.telemetry("");
    for f in frames_until(&mut after, 10, |_| false) {
        let (raw, truth) = (
            f["raw_um"].as_f64().unwrap(),
            f["truth_um"].as_f64().unwrap(),
        );
        assert!(
            (raw - truth).abs() < 0.05,
            "the new model's depth {raw} against truth {truth}"
        );
    }

    // Release, and another client may take control.
    let (code, _) = svc.call("DELETE", "/api/control", &[("x-zfocus-control", &key)], "");
    assert_eq!(code, 200);
    let (code, _) = svc.post("/api/control", None, json!({"name": "another"}));
    assert_eq!(code, 200);

    drop(ws);
    let (exit, log) = svc.terminate();
    assert_eq!(exit, Some(143), "{log}");
    assert!(!log.contains("FrameFailed"), "a frame failed: {log}");
    assert!(log.contains("frame loop ended (SIGTERM received)"), "{log}");
}

/// Control bound to a WebSocket ends when it closes; a viewer's closing changes nothing.
#[test]
fn control_held_by_a_websocket_ends_when_it_closes() {
    let svc = Service::start(&["--seed", "4"]);
    let (_, c) = svc.post("/api/control", None, json!({"name": "page"}));
    let key = c["control"].as_str().unwrap().to_owned();
    let viewer = svc.telemetry("");
    let mut holder = svc.telemetry(&format!("?control={key}"));
    frames_until(&mut holder, 2, |_| false);
    drop(viewer);
    let (code, e) = svc.post("/api/control", None, json!({"name": "other"}));
    assert_eq!(code, 409, "{e}");
    holder.close(None).expect("close");
    while holder.read().is_ok() {}
    drop(holder);
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        let (code, _) = svc.post("/api/control", None, json!({"name": "other"}));
        if code == 200 {
            break;
        }
        assert!(
            Instant::now() < deadline,
            "control was not released when its socket closed"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// The pipette (`--scene pipette`): each frame classified and its tip located for the
/// view; the servo brings the tip from 60 um above focus to within 5 um, never below the
/// floor, with the servo's own validation of the request; the platforms' jobs refused.
#[test]
fn serve_runs_the_pipette_servo() {
    for (args, why) in [
        (
            vec!["--scene", "pipette", "--model", "m.json"],
            "--cnn-model",
        ),
        (vec!["--scene", "pipette", "--start-um", "130"], "+-120"),
        (
            vec!["--scene", "pipette", "--drift-um-per-s", "1"],
            "held still",
        ),
        (vec!["--floor-um", "12350"], "--scene pipette"),
        (
            vec![
                "--scene",
                "pipette",
                "--floor-um",
                "12600",
                "--start-um",
                "60",
            ],
            "below the floor",
        ),
    ] {
        let out = crate::support::zfocus(&[&["serve", "--sim"], &args[..]].concat());
        assert_eq!(out.status.code(), Some(2), "{args:?}");
        let err = crate::support::stderr(&out);
        assert!(err.contains(why), "{args:?}: {err}");
    }

    let svc = Service::launch(&["--scene", "pipette", "--start-um", "60", "--seed", "7"]);
    let (_, info) = svc.get("/api/info");
    assert_eq!(info["scene"], "pipette", "{info}");
    assert_eq!(info["estimator"], "cnn", "{info}");
    let mut ws = svc.telemetry("?frames=5");
    let (frames, binary) = frames_and_live(&mut ws, 8);
    assert!(binary >= 1, "no live frame");
    for f in &frames {
        assert!((f["truth_um"].as_f64().unwrap() - 60.0).abs() < 0.1, "{f}");
        // The classifier reads it within a class or two of 60 um.
        let cnn = f["raw_um"].as_f64().expect("the classifier's depth");
        assert!((cnn - 60.0).abs() <= 30.0, "{f}");
        let p = &f["pipette"];
        assert!(p["confidence"].as_f64().is_some_and(|c| c > 0.25), "{f}");
        let tip = p["tip"].as_array().expect("the tip is in the frame");
        assert!(
            tip.iter()
                .all(|v| v.as_f64().is_some_and(|x| (0.0..=1.0).contains(&x))),
            "{f}"
        );
        assert!(
            (f["manipulator_um"].as_f64().unwrap() - 12_560.0).abs() < 0.1,
            "{f}"
        );
    }

    let (code, e) = svc.post("/api/servo", None, json!({}));
    assert_eq!(code, 409, "a servo without control: {e}");
    let (_, c) = svc.post("/api/control", None, json!({"name": "pipette test"}));
    let key = c["control"].as_str().unwrap().to_owned();
    let k = Some(key.as_str());
    for (path, body) in [
        ("/api/lock", json!({"on": true, "target_um": 0.0})),
        ("/api/autofocus", json!({"strategy": "single-shot"})),
        ("/api/calibrate", json!({})),
    ] {
        let (code, e) = svc.post(path, k, body);
        assert_eq!(code, 409, "{path}: {e}");
        assert!(
            e["error"].as_str().unwrap().contains("platform"),
            "{path}: {e}"
        );
    }
    let (code, e) = svc.get("/api/model/curve");
    assert_eq!(code, 409, "{e}");
    for (body, why) in [
        (json!({"min_confidence": 1.5}), "min_confidence"),
        (json!({"floor": 12_400.0}), "unknown field"),
        (json!({"floor_um": "low"}), "invalid type"),
    ] {
        let (code, e) = svc.post("/api/servo", k, body.clone());
        assert_eq!(code, 400, "{body}: {e}");
        assert!(e["error"].as_str().unwrap().contains(why), "{body}: {e}");
    }
    let (_, status) = svc.get("/api/status");
    let at = |s: &Value, axis: &str| {
        s["axes"]
            .as_array()
            .unwrap()
            .iter()
            .find(|a| a["axis"] == axis)
            .map(|a| a["position_um"].as_f64().unwrap())
            .unwrap()
    };
    assert!(
        (at(&status, "manipulator") - 12_560.0).abs() < 0.05,
        "a refused request moved the manipulator: {status}"
    );
    let piezo = at(&status, "piezo");

    let (code, o) = svc.post("/api/servo", k, json!({"floor_um": 12_400.0}));
    assert_eq!(code, 200, "{o}");
    assert_eq!(o["converged"], true, "{o}");
    assert!(o["frames"].as_u64().unwrap() <= 5, "{o}");
    assert!(o["lowest_um"].as_f64().unwrap() >= 12_400.0, "{o}");
    assert_eq!(o["floor_um"], 12_400.0, "{o}");
    let d = o["final_defocus_um"].as_f64().unwrap();
    assert!(d.abs() <= 5.0, "ended {d:+.2} um from focus: {o}");
    // The frames after it agree, and the piezo never moved.
    let mut after = svc.telemetry("");
    for f in frames_until(&mut after, 3, |_| false) {
        assert!(
            (f["truth_um"].as_f64().unwrap() - d).abs() < 0.1,
            "{f} after a servo that ended at {d}"
        );
    }
    let (_, status) = svc.get("/api/status");
    // (The position read back wanders by its sensor's noise, a few nm.)
    assert!(
        (at(&status, "piezo") - piezo).abs() < 0.005,
        "the piezo moved: {status}"
    );
    drop(ws);
    let (exit, log) = svc.terminate();
    assert_eq!(exit, Some(143), "{log}");
    assert!(!log.contains("FrameFailed"), "a frame failed: {log}");
}

/// A token: required on every request; beyond loopback without one, serve refuses to start.
#[test]
fn a_token_is_required_when_given_and_beyond_loopback() {
    let out = crate::support::zfocus(&["serve", "--sim", "--listen", "0.0.0.0:0"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(
        crate::support::stderr(&out).contains("--token"),
        "{}",
        crate::support::stderr(&out)
    );
    let out = crate::support::zfocus(&["serve", "--sim", "--listen", "127.0.0.1:0", "--fps", "0"]);
    assert_eq!(out.status.code(), Some(2));

    // Reserved characters: in a query the token travels percent-encoded.
    let token = "0123456789abcdef+t/k=n&%";
    let svc = Service::start(&["--token", token]);
    let (code, e) = svc.get("/api/status");
    assert_eq!(code, 401, "{e}");
    let (code, e) = svc.call(
        "GET",
        "/api/status",
        &[("authorization", "Bearer wrong-token-000000")],
        "",
    );
    assert_eq!(code, 401, "{e}");
    let bearer = format!("Bearer {token}");
    let (code, s) = svc.call("GET", "/api/status", &[("authorization", &bearer)], "");
    assert_eq!(code, 200, "{s}");
    let (code, s) = svc.get("/api/status?token=0123456789abcdef%2Bt%2Fk%3Dn%26%25");
    assert_eq!(code, 200, "the percent-encoded query token: {s}");
    let (code, e) = svc.get("/api/status?token=0123456789abcdef+t/k=n");
    assert_eq!(code, 401, "a query token that decodes to another: {e}");
    let (code, _) = svc.call("POST", "/api/stop", &[], "{}");
    assert_eq!(code, 401, "a stop without the token was taken");
}

/// A child process killed (and reaped) on drop, also when a test fails half-way.
struct Reaped(Child);

impl Drop for Reaped {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Headless Chromium, driven over the DevTools protocol (a WebSocket), killed on drop.
struct Browser {
    _child: Reaped,
    page: tungstenite::WebSocket<TcpStream>,
    next_id: u64,
    _profile: Scratch,
}

impl Browser {
    /// Opens `url` in a fresh headless Chromium (`ZFOCUS_CHROMIUM`, the binary).
    fn open(chromium: &str, url: &str) -> Browser {
        let profile = Scratch::new("serve-browser-profile");
        let mut child = Command::new(chromium)
            .args([
                "--headless",
                "--no-sandbox",
                "--disable-gpu",
                "--no-first-run",
                "--window-size=1400,860",
                "--remote-debugging-port=0",
            ])
            .arg(format!("--user-data-dir={}", profile.display()))
            .arg(url)
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {chromium}: {e}"));
        // Killed if anything below fails.
        let stderr = child.stderr.take().expect("stderr");
        let child = Reaped(child);
        let mut err = BufReader::new(stderr);
        let mut line = String::new();
        let port = loop {
            line.clear();
            assert!(
                err.read_line(&mut line).expect("chromium's stderr") > 0,
                "chromium ended"
            );
            if let Some(rest) = line
                .trim()
                .strip_prefix("DevTools listening on ws://127.0.0.1:")
            {
                break rest.split('/').next().expect("a port").to_owned();
            }
        };
        // Keep draining stderr so that Chromium never blocks on a full pipe.
        std::thread::spawn(move || for _ in err.lines() {});
        let devtools = format!("127.0.0.1:{port}");
        let deadline = Instant::now() + Duration::from_secs(30);
        let ws_url = loop {
            let (_, list) = http(&devtools, "GET", "/json/list", &[], "");
            let list: Value = serde_json::from_str(&list).unwrap_or(Value::Null);
            let page = list.as_array().and_then(|l| {
                l.iter()
                    .find(|t| {
                        t["type"] == "page"
                            && t["url"].as_str().is_some_and(|u| u.starts_with("http"))
                    })
                    .and_then(|t| t["webSocketDebuggerUrl"].as_str().map(str::to_owned))
            });
            if let Some(u) = page {
                break u;
            }
            assert!(Instant::now() < deadline, "no page target: {list}");
            std::thread::sleep(Duration::from_millis(100));
        };
        let stream = TcpStream::connect(&devtools).expect("devtools");
        let (page, _) = tungstenite::client(ws_url, stream).expect("the page's DevTools socket");
        Browser {
            _child: child,
            page,
            next_id: 1,
            _profile: profile,
        }
    }

    /// Sends one DevTools command; its result.
    fn command(&mut self, method: &str, params: Value) -> Value {
        let id = self.next_id;
        self.next_id += 1;
        let m = json!({"id": id, "method": method, "params": params});
        self.page
            .send(tungstenite::Message::Text(m.to_string().into()))
            .expect("send");
        loop {
            if let tungstenite::Message::Text(t) = self.page.read().expect("devtools") {
                let v: Value = serde_json::from_str(t.as_str()).expect("JSON");
                if v["id"] == id {
                    assert!(v.get("error").is_none(), "{method}: {v}");
                    return v["result"].clone();
                }
            }
        }
    }

    /// Evaluates `js` in the page; its value.
    fn eval(&mut self, js: &str) -> Value {
        let r = self.command(
            "Runtime.evaluate",
            json!({"expression": js, "returnByValue": true}),
        );
        assert!(r.get("exceptionDetails").is_none(), "{js}: {r}");
        r["result"]["value"].clone()
    }

    /// Polls `js` until it is true (at most 30 s); an exception (the page still
    /// loading) counts as not yet.
    fn wait_for(&mut self, js: &str) {
        let deadline = Instant::now() + Duration::from_secs(30);
        loop {
            let r = self.command(
                "Runtime.evaluate",
                json!({"expression": js, "returnByValue": true}),
            );
            if r.get("exceptionDetails").is_none() && r["result"]["value"] == Value::Bool(true) {
                break;
            }
            assert!(
                Instant::now() < deadline,
                "never true in the page: {js}: {r}"
            );
            std::thread::sleep(Duration::from_millis(100));
        }
    }
}

/// The live view in headless Chromium: telemetry arrives and the plots draw it, "take
/// control" then "lock" brings the rig to Locked (seen on the page and through the API),
/// and a screenshot is saved (the README's). Needs Chromium: `.ci/run` installs it and
/// runs this with `ZFOCUS_CHROMIUM=$(command -v chromium) ... -- --ignored`.
#[test]
#[ignore = "needs headless Chromium (ZFOCUS_CHROMIUM); .ci/run runs it"]
fn browser() {
    let chromium = std::env::var("ZFOCUS_CHROMIUM")
        .expect("ZFOCUS_CHROMIUM: the chromium binary this test drives");
    let svc = Service::start(&["--seed", "5"]);
    let mut b = Browser::open(&chromium, &format!("http://{}/", svc.address));

    // Telemetry reaches the page; the plots and the lock state follow it.
    b.wait_for("series.t.length > 50 && info !== null");
    assert_eq!(
        b.eval("document.getElementById('lock').textContent"),
        "Idle"
    );
    assert_eq!(
        b.eval("document.getElementById('conn').textContent"),
        "live"
    );
    let drawn = |id: &str| {
        format!(
            "(() => {{ const c = document.getElementById('{id}'); \
             const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data; \
             let n = 0; for (let i = 3; i < d.length; i += 4) if (d[i] > 0) n++; return n; }})()"
        )
    };
    let before = b.eval(&drawn("depth")).as_u64().expect("pixels");
    assert!(before > 500, "the depth plot drew {before} pixels");
    // The calibration's curve: the model's measures to choose from, its frames drawn, and
    // this frame's point (its red) on it.
    b.wait_for("curve !== null && document.getElementById('measure').options.length === 4");
    assert_eq!(
        b.eval("document.getElementById('measure').value"),
        "laplacian_variance"
    );
    let points = b.eval("curve.depth_um.length").as_u64().expect("frames");
    assert!(points >= 100, "the curve has {points} calibration frames");
    let curve_px = b.eval(&drawn("curve")).as_u64().expect("pixels");
    assert!(curve_px > 300, "the curve drew {curve_px} pixels");
    let red = "(() => { const c = document.getElementById('curve'); \
        const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data; \
        let n = 0; for (let i = 0; i < d.length; i += 4) \
        if (d[i] > 200 && d[i + 1] < 80 && d[i + 2] < 80 && d[i + 3] > 200) n++; return n; })()";
    assert!(
        b.eval(red).as_u64().expect("pixels") > 10,
        "no current frame on the curve"
    );
    let first = b
        .eval("series.t[series.t.length - 1]")
        .as_f64()
        .expect("time");
    b.wait_for(&format!("series.t[series.t.length - 1] > {first} + 0.5"));
    b.wait_for("document.getElementById('frame').width > 0 && document.getElementById('frame').width <= 256");

    // Take control, lock: Locked on the page and on the rig.
    b.eval("document.getElementById('take').click(); true");
    b.wait_for("control !== null");
    b.eval("document.getElementById('lockon').click(); true");
    b.wait_for("document.getElementById('lock').textContent === 'Locked'");
    let (_, status) = svc.get("/api/status");
    assert_eq!(status["lock"], "Locked", "{status}");
    assert_eq!(status["control"], "browser", "{status}");
    // A second of plotting while locked, then the screenshot.
    let t = b
        .eval("series.t[series.t.length - 1]")
        .as_f64()
        .expect("time");
    b.wait_for(&format!("series.t[series.t.length - 1] > {t} + 1.0"));
    let shot = b.command("Page.captureScreenshot", json!({"format": "png"}));
    use base64::Engine as _;
    let png = base64::engine::general_purpose::STANDARD
        .decode(shot["data"].as_str().expect("data"))
        .expect("base64");
    assert_eq!(&png[1..4], b"PNG");
    let out = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("serve-live-view.png");
    std::fs::write(&out, &png).expect("write the screenshot");
    eprintln!("screenshot: {}", out.display());

    // Closing the page changes nothing on the rig: the lock holds.
    drop(b);
    std::thread::sleep(Duration::from_millis(300));
    let (_, status) = svc.get("/api/status");
    assert_eq!(status["lock"], "Locked", "{status}");
}
