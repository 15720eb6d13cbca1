//! The service's HTTP API and telemetry WebSocket (axum), and the live view page.
//!
//! Every request that acts on the rig is parsed strictly (unknown fields, missing
//! fields, numbers that are not finite: 400 with the reason, nothing sent), needs the
//! control key (`X-Zfocus-Control`), and is then run by the frame loop with the
//! library's own code, whose refusals come back as 422 with the controller's reason.

use std::future::Future;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Duration;

use axum::body::Bytes;
use axum::extract::ws::{Message, WebSocket, WebSocketUpgrade};
use axum::extract::{Query, Request, State};
use axum::http::{header, HeaderMap, StatusCode};
use axum::middleware::{self, Next};
use axum::response::{Html, IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use serde::Deserialize;
use serde_json::json;
use zfocus_protocol::Axis;

use super::{ApiError, Job, JobResult, Shared};

/// The live view: one page, its script and styles inline, nothing fetched from elsewhere.
pub const PAGE: &str = include_str!("page.html");

/// The longest a request waits for the frame loop to answer it.
const JOB_TIMEOUT: Duration = Duration::from_secs(300);

/// The highest live-frame rate a viewer may ask for, frames/s.
pub const MAX_LIVE_FRAME_HZ: f64 = 50.0;

/// The header that carries the control key.
pub const CONTROL_HEADER: &str = "x-zfocus-control";

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let status = StatusCode::from_u16(self.status).unwrap_or(StatusCode::BAD_REQUEST);
        (status, Json(json!({"error": self.error}))).into_response()
    }
}

/// The routes of the service.
pub fn router(shared: Arc<Shared>) -> Router {
    Router::new()
        .route("/", get(page))
        .route("/api/info", get(info))
        .route("/api/status", get(status))
        .route("/api/control", post(take_control).delete(release_control))
        .route("/api/move", post(move_axis))
        .route("/api/stop", post(stop))
        .route("/api/lock", post(lock))
        .route("/api/autofocus", post(autofocus))
        .route("/api/calibrate", post(calibrate))
        .route("/api/model/save", post(model_save))
        .route("/api/model/load", post(model_load))
        .route("/api/model/curve", get(model_curve))
        .route("/api/servo", post(servo))
        .route("/api/telemetry", get(telemetry))
        .fallback(not_found)
        .layer(middleware::from_fn_with_state(shared.clone(), check_token))
        .with_state(shared)
}

/// Serves `router` on `listener` (already bound) until `shutdown` completes, on a
/// one-thread tokio runtime of its own.
pub fn serve(
    listener: std::net::TcpListener,
    shared: Arc<Shared>,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_io()
        .enable_time()
        .build()?;
    runtime.block_on(async move {
        listener.set_nonblocking(true)?;
        let listener = tokio::net::TcpListener::from_std(listener)?;
        axum::serve(listener, router(shared))
            .with_graceful_shutdown(shutdown)
            .await
    })
}

/// Completes once the service is ending (checked every 50 ms).
pub async fn ending(shared: Arc<Shared>) {
    while !shared.is_ending() {
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

async fn not_found() -> ApiError {
    ApiError {
        status: 404,
        error: "no such endpoint (see GET /api/info for the API)".into(),
    }
}

/// Beyond loopback, every request carries the token: `Authorization: Bearer T`, or
/// `?token=T` (the page's WebSocket, a browser's first load).
async fn check_token(State(s): State<Arc<Shared>>, request: Request, next: Next) -> Response {
    if let Some(token) = &s.token {
        let bearer = request
            .headers()
            .get(header::AUTHORIZATION)
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.strip_prefix("Bearer "));
        // Percent-decoded, as a browser encodes a token with reserved characters.
        let query = request.uri().query().and_then(|q| {
            form_urlencoded::parse(q.as_bytes())
                .find(|(k, _)| k == "token")
                .map(|(_, v)| v.into_owned())
        });
        let ok = bearer == Some(token.as_str()) || query.as_deref() == Some(token.as_str());
        if !ok {
            return ApiError {
                status: 401,
                error: "this service needs its token: Authorization: Bearer TOKEN".into(),
            }
            .into_response();
        }
    }
    next.run(request).await
}

async fn page() -> Html<&'static str> {
    Html(PAGE)
}

/// Hands `job` to the frame loop and waits for its answer.
async fn run_job(s: &Shared, job: Job) -> JobResult {
    if s.is_ending() {
        return Err(ApiError::unavailable("the service is stopping"));
    }
    let name = job.name();
    let (tx, rx) = tokio::sync::oneshot::channel();
    s.jobs
        .send((job, tx))
        .map_err(|_| ApiError::unavailable("the frame loop has ended"))?;
    match tokio::time::timeout(JOB_TIMEOUT, rx).await {
        Ok(Ok(answer)) => answer,
        Ok(Err(_)) => Err(ApiError::unavailable(format!(
            "the frame loop ended before answering the {name} request"
        ))),
        Err(_) => Err(ApiError::unavailable(format!(
            "no answer to the {name} request within {} s; its outcome is unknown",
            JOB_TIMEOUT.as_secs()
        ))),
    }
}

fn answer(result: JobResult) -> Response {
    match result {
        Ok(v) => Json(v).into_response(),
        Err(e) => e.into_response(),
    }
}

/// Parses a request body strictly: an empty body reads as `{}`.
fn parse<T: serde::de::DeserializeOwned>(body: &Bytes) -> Result<T, ApiError> {
    let text = if body.iter().all(u8::is_ascii_whitespace) {
        &b"{}"[..]
    } else {
        &body[..]
    };
    serde_json::from_slice(text)
        .map_err(|e| ApiError::bad_request(format!("bad request body: {e}")))
}

fn finite(name: &str, v: f64) -> Result<f64, ApiError> {
    if v.is_finite() {
        Ok(v)
    } else {
        Err(ApiError::bad_request(format!(
            "{name} must be a finite number"
        )))
    }
}

fn control_key(headers: &HeaderMap) -> Option<&str> {
    headers.get(CONTROL_HEADER).and_then(|v| v.to_str().ok())
}

async fn info(State(s): State<Arc<Shared>>) -> Response {
    let rig = match run_job(&s, Job::Info).await {
        Ok(v) => v,
        Err(e) => return e.into_response(),
    };
    let mut v = s.info.clone();
    if let serde_json::Value::Object(m) = &mut v {
        m.insert("rig".into(), rig);
        m.insert("control".into(), json!(s.control.holder()));
    }
    Json(v).into_response()
}

async fn status(State(s): State<Arc<Shared>>) -> Response {
    let mut result = run_job(&s, Job::Status).await;
    if let Ok(serde_json::Value::Object(m)) = &mut result {
        m.insert("control".into(), json!(s.control.holder()));
    }
    answer(result)
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct TakeControl {
    #[serde(default)]
    name: Option<String>,
}

async fn take_control(State(s): State<Arc<Shared>>, body: Bytes) -> Response {
    let req: TakeControl = match parse(&body) {
        Ok(r) => r,
        Err(e) => return e.into_response(),
    };
    let name = req.name.unwrap_or_else(|| "a client".into());
    if name.len() > 64 {
        return ApiError::bad_request("name: at most 64 bytes").into_response();
    }
    answer(
        s.control
            .take(&name)
            .map(|key| json!({"control": key, "name": name})),
    )
}

async fn release_control(State(s): State<Arc<Shared>>, headers: HeaderMap) -> Response {
    answer(
        s.control
            .release(control_key(&headers))
            .map(|()| json!({"released": true})),
    )
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct MoveRequest {
    axis: String,
    #[serde(default)]
    to_um: Option<f64>,
    #[serde(default)]
    by_um: Option<f64>,
}

fn axis_named(name: &str) -> Result<Axis, ApiError> {
    match name {
        "piezo" => Ok(Axis::Piezo),
        "manipulator" => Ok(Axis::Manipulator),
        other => Err(ApiError::bad_request(format!(
            "axis {other:?}: piezo or manipulator"
        ))),
    }
}

async fn move_axis(State(s): State<Arc<Shared>>, headers: HeaderMap, body: Bytes) -> Response {
    let job = (|| -> Result<Job, ApiError> {
        let req: MoveRequest = parse(&body)?;
        let axis = axis_named(&req.axis)?;
        let to_um = req.to_um.map(|v| finite("to_um", v)).transpose()?;
        let by_um = req.by_um.map(|v| finite("by_um", v)).transpose()?;
        if to_um.is_some() == by_um.is_some() {
            return Err(ApiError::bad_request("give exactly one of to_um and by_um"));
        }
        s.control.check(control_key(&headers))?;
        Ok(Job::Move { axis, to_um, by_um })
    })();
    match job {
        Ok(job) => answer(run_job(&s, job).await),
        Err(e) => e.into_response(),
    }
}

/// Anyone may stop the rig; a running job's next command is refused first.
async fn stop(State(s): State<Arc<Shared>>, body: Bytes) -> Response {
    if let Err(e) = parse::<serde_json::Map<String, serde_json::Value>>(&body).and_then(|m| {
        if m.is_empty() {
            Ok(())
        } else {
            Err(ApiError::bad_request("stop takes no fields"))
        }
    }) {
        return e.into_response();
    }
    s.cancel.store(true, Ordering::SeqCst);
    answer(run_job(&s, Job::Stop).await)
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct LockRequest {
    on: bool,
    #[serde(default)]
    target_um: f64,
}

async fn lock(State(s): State<Arc<Shared>>, headers: HeaderMap, body: Bytes) -> Response {
    let job = (|| -> Result<Job, ApiError> {
        let req: LockRequest = parse(&body)?;
        let target_um = finite("target_um", req.target_um)?;
        s.control.check(control_key(&headers))?;
        Ok(Job::Lock {
            on: req.on,
            target_um,
        })
    })();
    match job {
        Ok(job) => answer(run_job(&s, job).await),
        Err(e) => e.into_response(),
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct AutofocusRequest {
    strategy: String,
}

async fn autofocus(State(s): State<Arc<Shared>>, headers: HeaderMap, body: Bytes) -> Response {
    let job = (|| -> Result<Job, ApiError> {
        let req: AutofocusRequest = parse(&body)?;
        let strategy = crate::autofocus::Strategy::by_name(&req.strategy).ok_or_else(|| {
            ApiError::bad_request(format!(
                "strategy {:?}: one of {}",
                req.strategy,
                crate::autofocus::Strategy::NAMES.join(", ")
            ))
        })?;
        s.control.check(control_key(&headers))?;
        Ok(Job::Autofocus { strategy })
    })();
    match job {
        Ok(job) => answer(run_job(&s, job).await),
        Err(e) => e.into_response(),
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ServoRequest {
    floor_um: Option<f64>,
    roi_offset_um: Option<f64>,
    min_confidence: Option<f64>,
}

/// The pipette servo from where the tip is (its options are checked by the servo's own
/// validation, as `zfocus servo` checks them).
async fn servo(State(s): State<Arc<Shared>>, headers: HeaderMap, body: Bytes) -> Response {
    let job = (|| -> Result<Job, ApiError> {
        let req: ServoRequest = parse(&body)?;
        s.control.check(control_key(&headers))?;
        Ok(Job::Servo {
            floor_um: req.floor_um,
            roi_offset_um: req.roi_offset_um,
            min_confidence: req.min_confidence,
        })
    })();
    match job {
        Ok(job) => answer(run_job(&s, job).await),
        Err(e) => e.into_response(),
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct CalibrateRequest {
    #[serde(default = "default_half_range")]
    half_range_um: f64,
    #[serde(default = "default_step")]
    step_um: f64,
}

fn default_half_range() -> f64 {
    3.0
}

fn default_step() -> f64 {
    0.02
}

/// The largest calibration sweep, frames.
const MAX_SWEEP_FRAMES: f64 = 2001.0;

async fn calibrate(State(s): State<Arc<Shared>>, headers: HeaderMap, body: Bytes) -> Response {
    let job = (|| -> Result<Job, ApiError> {
        let req: CalibrateRequest = parse(&body)?;
        let half = finite("half_range_um", req.half_range_um)?;
        let step = finite("step_um", req.step_um)?;
        if !(half > 0.0 && half <= 10.0) {
            return Err(ApiError::bad_request("half_range_um: in (0, 10] um"));
        }
        if !(step >= 0.001 && step <= half) {
            return Err(ApiError::bad_request(
                "step_um: from 0.001 um to half_range_um",
            ));
        }
        if 2.0 * (half / step).round() + 1.0 > MAX_SWEEP_FRAMES {
            return Err(ApiError::bad_request(format!(
                "a sweep of at most {MAX_SWEEP_FRAMES} frames: make step_um larger"
            )));
        }
        s.control.check(control_key(&headers))?;
        Ok(Job::Calibrate {
            half_range_um: half,
            step_um: step,
        })
    })();
    match job {
        Ok(job) => answer(run_job(&s, job).await),
        Err(e) => e.into_response(),
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ModelRequest {
    path: std::path::PathBuf,
}

async fn model_save(State(s): State<Arc<Shared>>, headers: HeaderMap, body: Bytes) -> Response {
    model_job(&s, &headers, &body, |path| Job::SaveModel { path }).await
}

async fn model_load(State(s): State<Arc<Shared>>, headers: HeaderMap, body: Bytes) -> Response {
    model_job(&s, &headers, &body, |path| Job::LoadModel { path }).await
}

/// The model's calibration curve (read-only: no control needed).
async fn model_curve(State(s): State<Arc<Shared>>) -> Response {
    match run_job(&s, Job::Curve).await {
        Ok(v) => Json(v).into_response(),
        Err(e) => e.into_response(),
    }
}

async fn model_job(
    s: &Shared,
    headers: &HeaderMap,
    body: &Bytes,
    job: impl FnOnce(std::path::PathBuf) -> Job,
) -> Response {
    let req: ModelRequest = match parse(body) {
        Ok(r) => r,
        Err(e) => return e.into_response(),
    };
    if req.path.as_os_str().is_empty() {
        return ApiError::bad_request("path must not be empty").into_response();
    }
    if let Err(e) = s.control.check(control_key(headers)) {
        return e.into_response();
    }
    answer(run_job(s, job(req.path)).await)
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct TelemetryQuery {
    /// Live frames per second wanted (0: none).
    #[serde(default)]
    frames: Option<f64>,
    /// A control key this socket holds control with (released when it closes).
    #[serde(default)]
    control: Option<String>,
    /// The service's token (checked by the middleware).
    #[serde(default)]
    #[allow(dead_code)]
    token: Option<String>,
}

async fn telemetry(
    State(s): State<Arc<Shared>>,
    query: Result<Query<TelemetryQuery>, axum::extract::rejection::QueryRejection>,
    ws: WebSocketUpgrade,
) -> Response {
    let Query(q) = match query {
        Ok(q) => q,
        Err(e) => return ApiError::bad_request(e.body_text()).into_response(),
    };
    let hz = q.frames.unwrap_or(0.0);
    if !(hz.is_finite() && (0.0..=MAX_LIVE_FRAME_HZ).contains(&hz)) {
        return ApiError::bad_request(format!(
            "frames={hz}: live frames per second in 0..={MAX_LIVE_FRAME_HZ}"
        ))
        .into_response();
    }
    ws.on_upgrade(move |socket| stream(socket, s, hz, q.control))
}

async fn stream(mut socket: WebSocket, s: Arc<Shared>, hz: f64, control: Option<String>) {
    let mut telemetry = s.telemetry.subscribe();
    // Subscribed only when frames are wanted: the loop renders none for nobody.
    let mut live = (hz > 0.0).then(|| s.live.subscribe());
    let mut key = control.filter(|k| s.control.socket_opened(k));
    let mut frames = tokio::time::interval(Duration::from_secs_f64(1.0 / hz.max(0.1)));
    frames.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let mut check = tokio::time::interval(Duration::from_millis(100));
    loop {
        tokio::select! {
            m = telemetry.recv() => match m {
                Ok(text) => {
                    if socket.send(Message::Text(text.as_ref().into())).await.is_err() {
                        break;
                    }
                }
                Err(tokio::sync::broadcast::error::RecvError::Lagged(n)) => {
                    let note = json!({"type": "event", "t_s": null, "event": "Lagged",
                        "detail": format!("this viewer fell behind: {n} messages dropped")});
                    if socket.send(Message::Text(note.to_string().into())).await.is_err() {
                        break;
                    }
                }
                Err(tokio::sync::broadcast::error::RecvError::Closed) => break,
            },
            _ = frames.tick(), if live.is_some() => {
                let Some(live) = live.as_mut() else { continue };
                if live.has_changed().unwrap_or(false) {
                    let frame = live.borrow_and_update().clone();
                    if let Some(f) = frame {
                        if socket.send(Message::Binary(f.to_message().into())).await.is_err() {
                            break;
                        }
                    }
                }
            },
            incoming = socket.recv() => match incoming {
                None | Some(Err(_)) | Some(Ok(Message::Close(_))) => break,
                // {"control": KEY}: this socket now holds the control taken with KEY
                // (released when it closes), without reconnecting.
                Some(Ok(Message::Text(t))) => {
                    let asked = serde_json::from_str::<serde_json::Value>(t.as_str())
                        .ok()
                        .and_then(|v| v.get("control").and_then(|k| k.as_str()).map(str::to_owned));
                    if let Some(k) = asked {
                        if key.is_none() && s.control.socket_opened(&k) {
                            key = Some(k);
                        }
                    }
                }
                Some(Ok(_)) => {}
            },
            _ = check.tick() => {
                if s.is_ending() {
                    let _ = socket.send(Message::Close(None)).await;
                    break;
                }
            },
        }
    }
    if let Some(k) = key {
        s.control.socket_closed(&k);
    }
}
