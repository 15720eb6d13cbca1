//! `zfocus serve`: the simulated rig as a long-running service with an HTTP API, a
//! telemetry WebSocket and a live view ([`zfocus::serve`]).

use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use anyhow::{bail, Context as _};
use clap::Args;
use serde_json::json;

use zfocus::serve::{FrameLoop, LoopConfig, Shared};

mod live;

/// The channel the frame loop takes its jobs from.
type Jobs = std::sync::mpsc::Receiver<(
    zfocus::serve::Job,
    tokio::sync::oneshot::Sender<zfocus::serve::JobResult>,
)>;

/// What the frame loop sends the controller: the GPR's depth from the whole frame, with
/// the model's measurement sigma (the input-noise sigma; a model without it, its sigma
/// scaled by the cross-validated ratio), as `track` does on the platforms.
fn estimator_config() -> zfocus::hybrid::EstimatorConfig {
    zfocus::hybrid::EstimatorConfig {
        estimators: vec![zfocus::hybrid::Estimator::Gpr],
        cnn_depth: zfocus::hybrid::CnnDepth::Mean,
        sigma_scale: zfocus::hybrid::SigmaScale::InputNoise,
        increment_sigma_scale: 1.0,
        increment_gate: None,
        gpr_pose: Some("platform".into()),
        region: zfocus::calibrate::Region::Whole,
    }
}

/// `long_about` of `zfocus serve`.
pub const SERVE_ABOUT: &str = "\
Run the rig as a service: one process owns the link and the camera and runs one
frame loop (capture -> focus measures -> GPR depth -> the measurement to the
controller's Kalman filter -> the focus state back) at --fps frames/s, and an HTTP
API with a live view in the browser. It prints http://ADDRESS:PORT/ once it listens;
open it for the live view (the frame, depth against time, the object against the
focal plane, the lock's state, residual and piezo headroom, events, controls).

The API (JSON; see the README for curl examples):
  GET  /api/info                 the rig and the service
  GET  /api/status               as `stage status --json`, plus the lock by name
  POST /api/control              take control: {\"name\": \"...\"} -> {\"control\": KEY}
  DELETE /api/control            release it (header X-Zfocus-Control: KEY)
  POST /api/move                 {\"axis\": \"piezo\", \"to_um\": 52.0} or {\"by_um\": ...}
  POST /api/lock                 {\"on\": true, \"target_um\": 0.0}, {\"on\": false}
  POST /api/autofocus            {\"strategy\": \"single-shot\"} (zstack, brent, coarse-fine, lock)
  POST /api/calibrate            {\"half_range_um\": 3.0, \"step_um\": 0.02}: a piezo sweep about
                                 where it is (the object in focus there), a new model, in use
  POST /api/model/save|load      {\"path\": \"FILE\"} (save never replaces a file)
  GET  /api/model/curve          the model's calibration: depths and each focus measure
  POST /api/servo                --scene pipette: the tip into focus with the manipulator,
                                 from where it is; {\"floor_um\": F, \"roi_offset_um\": R,
                                 \"min_confidence\": C} override the service's options
  POST /api/stop                 stop every axis and release the lock (anyone may)
  GET  /api/telemetry            WebSocket: each frame's telemetry and each event as
                                 JSON text; ?frames=HZ adds the live frame (binary)
Every request that acts on the rig needs the control key; the first client to take
control holds it until it releases it, its WebSocket (opened with ?control=KEY, or
sent {\"control\": KEY}) closes, or it is silent for 30 s. Viewers need nothing.
Bad JSON, unknown fields or numbers that are not finite are refused with 400 and
nothing moves; a target beyond the soft limits is refused by the controller (422,
its reason).

It binds 127.0.0.1 only. --listen with another address also needs --token: every
request must then carry `Authorization: Bearer TOKEN` (the page: open it as
http://ADDRESS:PORT/?token=TOKEN).

On a real rig (--port PATH --camera gige[:ID] --model FILE, the `genicam` build): the
controller on the port, the live camera's frames (its settings as for `track`), and a
GPR calibrated on this camera with the object still (`zfocus calibrate --port PATH
--camera gige --out model.json`). The camera's clock is put on the controller's
before the first frame and kept there. Nothing is simulated: no truth in the
telemetry, and a vendor stage is not served yet.

On the simulated rig (--sim) the platform (--scene) sits on the piezo, which rides on the manipulator; the rig runs on its
stepped clock, paced by this host's wall clock one frame at a time, so a move or an
autofocus run completes in simulated time between two frames. The GPR model is
--model FILE, or a calibration sweep of +-3 um done first (as `track` does).

--scene pipette: the pipette held by the manipulator (tip in focus at 12500 um), at
10 frames/s by default. Each frame is read by paper 2's depth classifier
(--cnn-model, default the shipped models/pipette-depth.onnx) and its tip located, for
the view; POST /api/servo runs the pipette servo (as `zfocus servo`), never below
--floor-um. The lock, autofocus and calibration need a platform's depth model and
are refused (409).

Ctrl-C or SIGTERM releases the lock, stops what the service started and exits
(130 / 143).

Examples:
  zfocus serve --sim
  zfocus serve --sim --scene pipette --start-um 60
  zfocus serve --port /dev/ttyACM0 --camera gige --model model.json --fps 100";

/// `zfocus serve`.
#[derive(Debug, Clone, Args)]
pub struct ServeArgs {
    /// Serve the simulated rig.
    #[arg(long, conflicts_with = "port")]
    pub sim: bool,
    /// A real rig: --port PATH --camera gige[:ID] and the camera's settings (the
    /// `genicam` build), with --model FILE.
    #[command(flatten)]
    pub rig: crate::cli::common::genicam::LiveRigArgs,
    /// The simulated scene: platform-a, platform-b, or pipette.
    #[arg(long, default_value = "platform-a")]
    pub scene: String,
    /// The GPR depth model (from `zfocus calibrate`); without it, a calibration sweep.
    #[arg(long, value_name = "FILE")]
    pub model: Option<PathBuf>,
    /// Frames per second of the frame loop (default 50; the pipette's 800 x 800 frames 10).
    #[arg(long)]
    pub fps: Option<f64>,
    /// --scene pipette: the depth classifier (ONNX, its .json card beside it); default
    /// the shipped models/pipette-depth.onnx.
    #[arg(long, value_name = "FILE")]
    pub cnn_model: Option<PathBuf>,
    /// --scene pipette: the classifier's inference engine.
    #[arg(long, value_enum, default_value = "auto")]
    pub backend: zfocus::cnn::BackendChoice,
    /// --scene pipette: the lowest position the servo may send the tip to, um
    /// (default: 150 um below focus, 12350).
    #[arg(long, value_name = "UM", allow_negative_numbers = true)]
    pub floor_um: Option<f64>,
    /// Address to listen on. Beyond loopback it needs --token.
    #[arg(long, default_value = "127.0.0.1:8470", value_name = "ADDR:PORT")]
    pub listen: SocketAddr,
    /// The token every request must carry when --listen is not a loopback address (at
    /// least 16 characters).
    #[arg(long, value_name = "TOKEN")]
    pub token: Option<String>,
    /// Where the object starts, um of defocus (the pipette: within +-120 um).
    #[arg(long, default_value_t = 0.0, allow_hyphen_values = true)]
    pub start_um: f64,
    /// A slow drift of the object in z, um/s (a sample that creeps; the lock follows it).
    #[arg(long, default_value_t = 0.0, allow_hyphen_values = true)]
    pub drift_um_per_s: f64,
    /// Fraction of the link's bytes the simulated rig corrupts (each way), 0..0.05.
    #[arg(long, default_value_t = 0.0)]
    pub corrupt: f64,
    /// Seed of the simulated rig and camera.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
}

/// Runs `zfocus serve`: 0 when it ended on request, 130 / 143 on SIGINT / SIGTERM (the
/// rig stopped first), 1 on a failure, `usage` on a bad command line.
pub fn main(mut a: ServeArgs, usage: u8) -> ExitCode {
    use crate::cli::common::print_error;
    if let Err(e) = a.rig.apply_rig_file(a.sim).and_then(|()| validate(&a)) {
        print_error(&format!("{e:#}"), false);
        return ExitCode::from(usage);
    }
    match run(&a) {
        Ok(()) => match zfocus::interrupt::requested() {
            Some(signal) => ExitCode::from(zfocus::interrupt::exit_code(signal)),
            None => ExitCode::SUCCESS,
        },
        Err(e) => {
            print_error(&format!("{e:#}"), false);
            crate::cli::common::failure_code()
        }
    }
}

/// Where the simulated manipulator holds the pipette's tip in focus, um.
const PIPETTE_FOCUS_UM: f64 = 12_500.0;

impl ServeArgs {
    fn pipette(&self) -> bool {
        self.scene == "pipette"
    }

    fn fps(&self) -> f64 {
        self.fps.unwrap_or(if self.pipette() { 10.0 } else { 50.0 })
    }

    fn servo_options(&self) -> zfocus::servo::ServoOptions {
        zfocus::servo::ServoOptions::with_floor(self.floor_um.unwrap_or(PIPETTE_FOCUS_UM - 150.0))
    }
}

fn validate(a: &ServeArgs) -> anyhow::Result<()> {
    a.rig.no_vendor("serve")?;
    let live = a.rig.select(a.sim, "serve", " --model FILE", || Ok(()))?;
    if live.is_some() {
        return validate_live(a);
    }
    if !matches!(a.scene.as_str(), "platform-a" | "platform-b" | "pipette") {
        bail!(
            "--scene {}: serve runs platform-a, platform-b (tracked by their GPR) or pipette (the servo)",
            a.scene
        );
    }
    check_fps(a)?;
    if a.pipette() {
        if a.model.is_some() {
            bail!(
                "--model is a platform's GPR depth model; the pipette's classifier is --cnn-model"
            );
        }
        if a.drift_um_per_s != 0.0 {
            bail!("--drift-um-per-s: the pipette is held still by the manipulator");
        }
        if !a.start_um.is_finite() || a.start_um.abs() > 120.0 {
            bail!(
                "--start-um {}: the tip starts within +-120 um of focus (the classifier's range)",
                a.start_um
            );
        }
        a.servo_options()
            .validate()
            .map_err(|e| anyhow::anyhow!("--floor-um: {e}"))?;
        if PIPETTE_FOCUS_UM + a.start_um < a.servo_options().floor_um {
            bail!(
                "--start-um {}: the tip would start below the floor ({} um)",
                a.start_um,
                a.servo_options().floor_um
            );
        }
    } else {
        if a.cnn_model.is_some() || a.floor_um.is_some() {
            bail!("--cnn-model and --floor-um are for --scene pipette (the servo)");
        }
        if !a.start_um.is_finite() || a.start_um.abs() > 3.0 {
            bail!(
                "--start-um {}: the object starts within the model's +-3 um",
                a.start_um
            );
        }
    }
    if !a.drift_um_per_s.is_finite() || a.drift_um_per_s.abs() > 5.0 {
        bail!("--drift-um-per-s {}: at most 5 um/s", a.drift_um_per_s);
    }
    if !(a.corrupt.is_finite() && (0.0..0.05).contains(&a.corrupt)) {
        bail!("--corrupt {}: a fraction in 0..0.05", a.corrupt);
    }
    check_token(a)
}

/// Checks a `--port` service's arguments before anything is opened.
fn validate_live(a: &ServeArgs) -> anyhow::Result<()> {
    let Some(camera) = a.rig.camera.as_deref() else {
        bail!("serve --port needs --camera gige[:ID]: the live camera that sees the object (see `zfocus camera list`)");
    };
    crate::cli::common::genicam::gige_id(camera)?;
    if !a.scene.starts_with("platform") {
        bail!("--scene {}: serve --port runs a platform's loop (its GPR model); the pipette servo on a real rig is `zfocus servo --port`", a.scene);
    }
    if a.model.is_none() {
        bail!(
            "serve --port needs --model FILE: a GPR calibrated on this camera with the object \
             still (`zfocus calibrate --port {} --camera {camera} --out model.json`)",
            a.rig.port.as_deref().unwrap_or("PATH")
        );
    }
    for (flag, given) in [
        ("--start-um", a.start_um != 0.0),
        ("--drift-um-per-s", a.drift_um_per_s != 0.0),
        ("--corrupt", a.corrupt != 0.0),
    ] {
        if given {
            bail!("{flag} describes the simulated rig; on --port the object and the link are real");
        }
    }
    let fps = check_fps(a)?;
    check_token(a)?;
    #[cfg(not(feature = "genicam"))]
    {
        let _ = fps;
        bail!(crate::cli::common::genicam::NOT_BUILT);
    }
    #[cfg(feature = "genicam")]
    {
        crate::cli::common::genicam::settings(&a.rig.genicam, a.rig.genicam.frame_rate(fps))?;
        Ok(())
    }
}

/// The frame rate, within the loop's range.
fn check_fps(a: &ServeArgs) -> anyhow::Result<f64> {
    let fps = a.fps();
    if !(fps.is_finite() && zfocus::serve::FPS_RANGE.contains(&fps)) {
        bail!(
            "--fps {fps}: the frame loop runs at {}..={} frames/s",
            zfocus::serve::FPS_RANGE.start(),
            zfocus::serve::FPS_RANGE.end()
        );
    }
    Ok(fps)
}

/// A token beyond loopback, and a token worth the name.
fn check_token(a: &ServeArgs) -> anyhow::Result<()> {
    match (&a.token, a.listen.ip().is_loopback()) {
        (None, false) => bail!(
            "--listen {}: beyond loopback the service needs --token (every request must carry it)",
            a.listen
        ),
        (Some(t), _) if t.len() < 16 || t.chars().any(|c| !c.is_ascii_graphic()) => {
            bail!("--token: at least 16 printable characters, no spaces")
        }
        _ => Ok(()),
    }
}

/// What the frame loop sees with.
enum Sight {
    /// A platform's GPR depth model.
    Platform(Box<zfocus::depth::DepthModel>),
    /// The pipette's depth classifier.
    Pipette(Box<zfocus::cnn::Classifier>),
    /// A platform's GPR depth model, on a controller and a live camera (--port).
    Live(Box<zfocus::depth::DepthModel>),
}

fn sight(a: &ServeArgs) -> anyhow::Result<Sight> {
    if a.rig.port.is_some() {
        Ok(Sight::Live(Box::new(model(a)?)))
    } else if a.pipette() {
        let source = crate::cli::common::pipette_model(a.cnn_model.clone(), "--cnn-model")?;
        let classifier = zfocus::cnn::Classifier::load_from(&source, a.backend)
            .with_context(|| format!("cannot load the depth classifier {source}"))?;
        Ok(Sight::Pipette(Box::new(classifier)))
    } else {
        Ok(Sight::Platform(Box::new(model(a)?)))
    }
}

/// The GPR model: the file, or the calibration sweep `track` does.
fn model(a: &ServeArgs) -> anyhow::Result<zfocus::depth::DepthModel> {
    if a.model.is_none() {
        eprintln!(
            "calibrating a depth model on the simulated rig (+-3 um sweep; --model FILE skips this)"
        );
    }
    crate::cli::common::estimator::platform_model(a.model.as_deref(), &a.scene, a.seed, |_| {})
}

fn run(a: &ServeArgs) -> anyhow::Result<()> {
    // A signal is then only recorded: the frame loop stops the rig and ends, then the server.
    let _critical = zfocus::interrupt::Critical::enter();
    let listener = std::net::TcpListener::bind(a.listen)
        .with_context(|| format!("cannot listen on {}", a.listen))?;
    let address = listener.local_addr()?;
    let sight = sight(a)?;

    let (jobs_tx, jobs_rx) = std::sync::mpsc::channel();
    let (ready_tx, ready_rx) = std::sync::mpsc::channel::<Result<(), String>>();
    let (shared_tx, shared_rx) = std::sync::mpsc::channel::<Arc<Shared>>();
    let args = a.clone();
    let frame_loop = std::thread::Builder::new()
        .name("frame loop".into())
        .spawn(move || match sight {
            Sight::Live(model) => live::rig_thread(&args, *model, jobs_rx, ready_tx, shared_rx),
            sight => rig_thread(&args, sight, jobs_rx, ready_tx, shared_rx),
        })?;
    match ready_rx.recv() {
        Ok(Ok(())) => {}
        Ok(Err(why)) => bail!("{why}"),
        Err(_) => bail!("the frame loop ended while starting"),
    }
    let (telemetry, _) = tokio::sync::broadcast::channel(4096);
    let (live, _) = tokio::sync::watch::channel(None);
    let shared = Arc::new(Shared {
        jobs: jobs_tx,
        telemetry,
        live,
        cancel: Arc::new(AtomicBool::new(false)),
        ending: Arc::new(AtomicBool::new(false)),
        control: zfocus::serve::Control::default(),
        info: json!({
            "service": "zfocus serve",
            "version": env!("CARGO_PKG_VERSION"),
            "rig": null,
            "sim": a.rig.port.is_none(),
            "port": a.rig.port,
            "camera": a.rig.camera,
            "scene": a.scene,
            "fps": a.fps(),
            "estimator": if a.pipette() { "cnn" } else { "gpr" },
            "jobs": if a.pipette() {
                json!(["move", "stop", "servo"])
            } else {
                json!(["move", "stop", "lock", "autofocus", "calibrate", "model"])
            },
            "strategies": zfocus::autofocus::Strategy::NAMES,
            "telemetry": "/api/telemetry",
            "live_frame_max_px": zfocus::serve::LIVE_FRAME_MAX_PX,
        }),
        token: a.token.clone(),
    });
    if shared_tx.send(shared.clone()).is_err() {
        bail!("the frame loop ended while starting");
    }
    println!("http://{address}/");
    use std::io::Write as _;
    let _ = std::io::stdout().flush();
    let served = zfocus::serve::http::serve(
        listener,
        shared.clone(),
        zfocus::serve::http::ending(shared.clone()),
    );
    shared.ending.store(true, Ordering::SeqCst);
    let line = frame_loop
        .join()
        .unwrap_or_else(|_| "the frame loop panicked".to_owned());
    eprintln!("{line}");
    served.context("the HTTP server failed")?;
    Ok(())
}

/// The frame loop's thread: builds the simulated rig, its stage and camera, reports
/// ready (or why not), then runs until the service ends; its last line for the log.
fn rig_thread(
    a: &ServeArgs,
    sight: Sight,
    jobs: Jobs,
    ready: std::sync::mpsc::Sender<Result<(), String>>,
    shared: std::sync::mpsc::Receiver<Arc<Shared>>,
) -> String {
    use zfocus::sim::camera::{renderer_for, Mount, RigStage, SimCamera, SimCameraConfig};
    use zfocus::sim::{SimConfig, SimSession, Trajectory};
    const CENTRE_UM: f64 = 50.0;
    let built = (|| -> anyhow::Result<_> {
        let scene = zfocus::sim::Scene::by_name(&a.scene)?;
        let renderer = renderer_for(scene).context("cannot set up the simulated camera")?;
        let sim = SimSession::spawn(SimConfig {
            seed: a.seed,
            link_faults: zfocus::sim::LinkFaults::both(zfocus::sim::FaultRates {
                corrupt: a.corrupt,
                ..zfocus::sim::FaultRates::NONE
            }),
            ..SimConfig::stepped()
        })
        .context("cannot start the simulated rig")?;
        Ok((sim, renderer))
    })();
    let (sim, renderer) = match built {
        Ok(b) => b,
        Err(e) => {
            let _ = ready.send(Err(format!("{e:#}")));
            return "the rig did not start".into();
        }
    };
    let rig = sim.rig();
    let frame_loop = (|| -> anyhow::Result<_> {
        let mut stage = sim
            .stage_with(zfocus::LinkConfig::with(
                std::time::Duration::from_millis(20),
                40,
            ))
            .context("cannot open the rig's port")?;
        use zfocus::Stage as _;
        stage.move_to(zfocus::Axis::Piezo, CENTRE_UM)?;
        stage.pause(std::time::Duration::from_millis(200))?;
        let model = match sight {
            Sight::Platform(model) | Sight::Live(model) => *model,
            Sight::Pipette(classifier) => {
                use zfocus::sim::rig::{RigCamera, RigCameraConfig};
                let options = a.servo_options();
                zfocus::servo::place(&mut stage, PIPETTE_FOCUS_UM + a.start_um, &options)?;
                let camera = RigCamera::pipette_rendered_by(
                    rig,
                    renderer,
                    RigCameraConfig {
                        focus_um: PIPETTE_FOCUS_UM,
                        fps: a.fps(),
                        seed: a.seed,
                    },
                )?;
                let l =
                    zfocus::serve::PipetteLoop::new(stage, camera, *classifier, options, a.fps())
                        .map_err(|e| anyhow::anyhow!("{}", e.error))?;
                return Ok(Box::new(move |shared: &Shared, jobs| l.run(shared, jobs))
                    as Box<dyn FnOnce(&Shared, _) -> String + '_>);
            }
        };
        let manipulator_ref_um = rig
            .try_truth()
            .context("cannot read the rig's manipulator")?
            .manipulator_nm
            / 1000.0;
        let object = Trajectory::Static { z_um: a.start_um }.with_drift(a.drift_um_per_s);
        let camera = SimCamera::new(
            renderer,
            RigStage::new(rig),
            SimCameraConfig {
                object,
                focal_plane_z_um: CENTRE_UM,
                mount: Mount::Stacked { manipulator_ref_um },
                pose: None,
                fps: a.fps(),
                frames: None,
                seed: a.seed,
            },
        );
        let est_config = estimator_config();
        let l = FrameLoop::new(
            stage,
            camera,
            est_config,
            model,
            LoopConfig {
                fps: a.fps(),
                estimator: zfocus::hybrid::Estimator::Gpr,
                focuser: zfocus::autofocus::FocuserConfig::default(),
            },
        )
        .map_err(|e| anyhow::anyhow!("{}", e.error))?;
        Ok(Box::new(move |shared: &Shared, jobs| l.run(shared, jobs))
            as Box<dyn FnOnce(&Shared, _) -> String + '_>)
    })();
    start(frame_loop, jobs, &ready, &shared)
}

/// Reports the built frame loop ready (or why it is not), waits for the server, runs
/// the loop until the service ends; its last line for the log.
fn start(
    frame_loop: anyhow::Result<impl FnOnce(&Shared, Jobs) -> String>,
    jobs: Jobs,
    ready: &std::sync::mpsc::Sender<Result<(), String>>,
    shared: &std::sync::mpsc::Receiver<Arc<Shared>>,
) -> String {
    let frame_loop = match frame_loop {
        Ok(f) => f,
        Err(e) => {
            let _ = ready.send(Err(format!("{e:#}")));
            return "the frame loop did not start".into();
        }
    };
    let _ = ready.send(Ok(()));
    let Ok(shared) = shared.recv() else {
        return "the server did not start".into();
    };
    let line = frame_loop(&shared, jobs);
    shared.ending.store(true, Ordering::SeqCst);
    line
}
