//! `zfocus-sim`: the simulated rig as a stand-alone process behind a pseudo-terminal (or,
//! emulating a composite rig of vendor controllers, one pseudo-terminal per controller).

use std::io::Write;
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use nix::sys::signal::{SigSet, Signal};
use zfocus_hil_sim::camera::Trajectory;
use zfocus_hil_sim::emulate::{self, DeviceKind};
use zfocus_hil_sim::{BootState, ClockMode, FaultRates, LinkFaults, SimConfig, SimError, SimRig};

/// The zfocus simulated rig: the real controller firmware on a simulated piezo and
/// manipulator, reached through a pseudo-terminal exactly like hardware.
#[derive(Debug, Parser)]
#[command(name = "zfocus-sim", version)]
struct Cli {
    #[command(subcommand)]
    command: Cmd,
}

#[derive(Debug, Subcommand)]
enum Cmd {
    /// Create the pty, print `port: /dev/pts/N` on stdout and run the rig in real time.
    ///
    /// With two --emulate devices, each has its own pty, and the lines are `port: P1`
    /// (the first device's, for parsers that read one port), then `port KIND: P` for
    /// each device in the order given, e.g. `port pi-e709: P1` and `port mp285: P2`.
    /// Runs until interrupted (Ctrl-C, SIGINT or SIGTERM), or, with --exit-on-eof,
    /// until standard input is closed. Point a host at the printed path, e.g.
    /// `zfocus stage --port /dev/pts/N status`.
    Serve(ServeArgs),
}

/// Longest `--busy-poll-us`: 10 ms, far beyond any request's way over the pty, so that
/// a typo cannot keep a core busy for seconds after every byte.
const MAX_BUSY_POLL_US: u32 = 10_000;

#[derive(Debug, clap::Args)]
struct ServeArgs {
    /// Seed of every random source (sensor noise, link faults): same seed, same noise.
    #[arg(long, default_value_t = 1, value_name = "N")]
    seed: u64,
    /// Leave the manipulator unhomed at power-up, instead of homing it and parking it at 12.5 mm.
    #[arg(long)]
    fresh: bool,
    /// Emulate a vendor controller instead of the zfocus one, byte for byte at its baud
    /// rate, on the same plant: pi-e709 (PI E-709 piezo controller, GCS 2, 115200 baud, the
    /// piezo), mp285 (Sutter MP-285, 9600 baud, the manipulator's z) or mpc200 (Sutter
    /// MPC-200/325, 128000 baud, the manipulator's z). A composite rig of two, one per
    /// axis, each behind its own pty on the one plant: a comma list (`--emulate
    /// pi-e709,mp285`) or the flag given twice (`--emulate pi-e709 --emulate mp285`).
    /// The link faults apply to every device's line as usual.
    #[arg(long, value_name = "KIND[,KIND]", value_delimiter = ',')]
    emulate: Vec<String>,
    /// Probability that a byte has one bit flipped, each direction, in 0..=1 (0.01 = 1%).
    #[arg(long, default_value_t = 0.0, value_name = "RATE")]
    corrupt: f64,
    /// Probability that a byte is lost, each direction, in 0..=1.
    #[arg(long, default_value_t = 0.0, value_name = "RATE")]
    drop: f64,
    /// Probability that a byte is delayed (stalling the bytes behind it), each direction, in 0..=1.
    #[arg(long, default_value_t = 0.0, value_name = "RATE")]
    delay: f64,
    /// Longest delay of a delayed byte, microseconds.
    #[arg(long, default_value_t = 2_000, value_name = "US")]
    max_delay_us: u64,
    /// Busy-poll the ports for up to US microseconds: after each wake-up the rig thread
    /// keeps looking at them without sleeping, so a request that comes within US is
    /// read without the wake-up of a sleeping thread (with `zfocus track
    /// --busy-poll-us` on the host, both ends spin: the pty's own floor). Costs a busy
    /// core for that long after every wake-up: each request, and at least every 20 ms
    /// (idle, 1000 spins about 5-8 % of a core). 0 (the default) never spins; at most
    /// 10000.
    #[arg(long, default_value_t = 0, value_name = "US")]
    busy_poll_us: u32,
    /// Also stop when standard input reaches end of file (for a parent process that
    /// holds a pipe to the rig). Off by default: with stdin closed or /dev/null the
    /// rig would stop at once.
    #[arg(long)]
    exit_on_eof: bool,
    /// Also serve the rig's camera: `gige` puts it on the network as a GigE Vision
    /// camera (aravis's fake GigE Vision device; needs the `genicam` build). Each frame
    /// is rendered at the true position, at that moment, of the axis that carries the
    /// object, with the exposure, gain and pixel format (Mono8, Mono16) the client set.
    /// Prints `camera: gige:ID` after the port.
    #[arg(long, value_name = "KIND")]
    camera: Option<String>,
    /// The served camera's scene: platform-a, platform-b (on the piezo, in focus at
    /// 50 um) or pipette (on the manipulator, in focus at 12500 um).
    #[arg(long, default_value = "platform-a", value_name = "SCENE")]
    scene: String,
    /// The object's own motion relative to the stage: static, sine or triangle.
    #[arg(long, default_value = "static", value_name = "KIND")]
    trajectory: String,
    /// The motion's peak excursion, um.
    #[arg(long, default_value_t = 0.5, value_name = "UM")]
    amplitude_um: f64,
    /// The motion's period, s.
    #[arg(long, default_value_t = 5.0, value_name = "S")]
    period_s: f64,
    /// The address the camera serves on (one of this machine's).
    #[arg(long, default_value = "127.0.0.1", value_name = "ADDR")]
    camera_interface: String,
    /// The camera's serial number (it is found as Aravis-Fake-SERIAL).
    #[arg(long, default_value = "ZF01", value_name = "SERIAL")]
    camera_serial: String,
    /// The served camera's sensor, WxH px, at least the scene's frame (256x256 for the
    /// platforms, 800x800 for the pipette; the default): the rendered frame is repeated
    /// across a larger sensor, to measure a stream at a real camera's size.
    #[arg(long, value_name = "WxH")]
    camera_sensor: Option<String>,
}

/// Why `zfocus-sim` stopped with an error.
#[derive(Debug, thiserror::Error)]
enum ServeError {
    /// A rate flag is not a probability.
    #[error("{flag} {value}: not a probability; give a number in 0..=1, e.g. {flag} 0.01 for 1%")]
    Rate {
        /// The flag.
        flag: &'static str,
        /// Its value.
        value: f64,
    },
    /// Delays were asked for with no length.
    #[error("--delay {rate} needs --max-delay-us above 0")]
    ZeroDelay {
        /// The delay rate.
        rate: f64,
    },
    /// --busy-poll-us beyond its limit.
    #[error("--busy-poll-us {0} is too long: at most {MAX_BUSY_POLL_US} (a request takes tens to hundreds of us to arrive)")]
    BusyPoll(u32),
    /// The rig failed.
    #[error(transparent)]
    Sim(#[from] SimError),
    /// A camera argument is wrong, or the camera could not be served.
    #[error("{0}")]
    Camera(String),
    /// An unknown --emulate kind.
    #[error("--emulate {0:?}: unknown device; expected pi-e709, mp285 or mpc200")]
    Emulate(String),
    /// --emulate devices that cannot share one rig.
    #[error("--emulate {list}: {source}")]
    EmulateSet {
        /// The devices as given, comma-separated.
        list: String,
        /// Why they cannot share the rig.
        source: SimError,
    },
    /// --fresh with --emulate.
    #[error("--fresh boots the zfocus controller unhomed; it has no meaning with --emulate")]
    EmulateFresh,
}

impl ServeArgs {
    /// Validates the arguments into the rig's configuration.
    fn to_config(&self) -> Result<SimConfig, ServeError> {
        for (flag, value) in [
            ("--corrupt", self.corrupt),
            ("--drop", self.drop),
            ("--delay", self.delay),
        ] {
            if !(0.0..=1.0).contains(&value) {
                return Err(ServeError::Rate { flag, value });
            }
        }
        if self.delay > 0.0 && self.max_delay_us == 0 {
            return Err(ServeError::ZeroDelay { rate: self.delay });
        }
        if self.busy_poll_us > MAX_BUSY_POLL_US {
            return Err(ServeError::BusyPoll(self.busy_poll_us));
        }
        let rates = FaultRates {
            drop: self.drop,
            corrupt: self.corrupt,
            delay: self.delay,
            max_delay_us: self.max_delay_us,
        };
        let config = SimConfig {
            seed: self.seed,
            clock: ClockMode::RealTime,
            link_faults: LinkFaults::both(rates),
            boot: if self.fresh {
                BootState::Fresh
            } else {
                BootState::HomedAtMid
            },
            busy_poll: std::time::Duration::from_micros(self.busy_poll_us.into()),
            ..SimConfig::default()
        };
        config.validate()?;
        Ok(config)
    }

    /// The --emulate devices, in the order given, checked to fit on one rig; empty for
    /// the zfocus controller.
    fn devices(&self) -> Result<Vec<DeviceKind>, ServeError> {
        let kinds = self
            .emulate
            .iter()
            .map(|name| {
                let name = name.trim();
                DeviceKind::from_name(name).ok_or_else(|| ServeError::Emulate(name.to_owned()))
            })
            .collect::<Result<Vec<_>, _>>()?;
        if kinds.is_empty() {
            return Ok(kinds);
        }
        if self.fresh {
            return Err(ServeError::EmulateFresh);
        }
        emulate::check_devices(&kinds).map_err(|source| ServeError::EmulateSet {
            list: self.emulate.join(","),
            source,
        })?;
        Ok(kinds)
    }
}

/// The lines `serve` prints for the rig's ports: `port: P` for one, and for several the
/// first's `port: P1` (what a one-port parser reads), then `port KIND: P` for each.
fn port_lines(kinds: &[DeviceKind], paths: &[String]) -> Vec<String> {
    let first = paths.first().map_or("", String::as_str);
    let mut lines = vec![format!("port: {first}")];
    if kinds.len() > 1 {
        lines.extend(
            kinds
                .iter()
                .zip(paths)
                .map(|(kind, path)| format!("port {}: {path}", kind.name())),
        );
    }
    lines
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match cli.command {
        Cmd::Serve(args) => match serve(&args) {
            Ok(()) => ExitCode::SUCCESS,
            Err(e) => {
                eprintln!("zfocus-sim: {e}");
                ExitCode::FAILURE
            }
        },
    }
}

fn serve(args: &ServeArgs) -> Result<(), ServeError> {
    let config = args.to_config()?;
    let devices = args.devices()?;
    let plan = camera_plan(args)?;
    #[cfg(not(feature = "genicam"))]
    if plan.is_some() {
        return Err(ServeError::Camera(
            "--camera gige: this zfocus-sim was built without GenICam support; build it with \
             `cargo build -p zfocus-hil-sim --features genicam` (needs libaravis-dev, see the README)"
                .into(),
        ));
    }
    // Block the stop signals in this thread before any other starts, so every thread
    // inherits the mask and the signals wait for `sigwait` below (no handler, no unsafe).
    let mut stop = SigSet::empty();
    stop.add(Signal::SIGINT);
    stop.add(Signal::SIGTERM);
    stop.add(Signal::SIGHUP);
    stop.thread_block().map_err(|e| SimError::Io {
        doing: "blocking SIGINT/SIGTERM for an orderly stop",
        source: e.into(),
    })?;

    let rig = if devices.is_empty() {
        SimRig::spawn(config)?
    } else {
        SimRig::emulate_kinds(config, &devices)?
    };
    let mut out = std::io::stdout().lock();
    let printed = port_lines(&devices, rig.port_paths())
        .iter()
        .try_for_each(|line| writeln!(out, "{line}"))
        .and_then(|()| out.flush());
    drop(out);
    printed.map_err(|source| SimError::Io {
        doing: "printing the port paths",
        source,
    })?;

    let camera = serve_camera(args, plan, &rig)?;

    if args.exit_on_eof {
        std::thread::spawn(|| {
            let _ = std::io::copy(&mut std::io::stdin().lock(), &mut std::io::sink());
            // A process-directed signal reaches the `sigwait` in the main thread.
            let _ = nix::sys::signal::kill(nix::unistd::getpid(), Signal::SIGTERM);
        });
    }

    let signal = stop.wait().map_err(|e| SimError::Io {
        doing: "waiting for a stop signal",
        source: e.into(),
    })?;
    let now = rig.now();
    // Summed over every device's line on a composite rig.
    if let Ok(link) = rig.link_stats() {
        eprintln!(
            "zfocus-sim: {signal:?} at controller time {now}; to controller: {} bytes ({} dropped, {} corrupted); to host: {} bytes ({} dropped, {} corrupted)",
            link.to_controller.bytes_in,
            link.to_controller.dropped,
            link.to_controller.corrupted,
            link.to_host.bytes_in,
            link.to_host.dropped,
            link.to_host.corrupted,
        );
    }
    #[cfg(feature = "genicam")]
    if let Some(c) = &camera {
        let n = c.counters();
        eprintln!(
            "zfocus-sim: camera {}: {} frames served ({} not rendered), {:.1} ms to render one",
            c.id(),
            n.frames(),
            n.failed(),
            n.mean_render_s() * 1e3
        );
    }
    // The camera stops before the rig it reads.
    #[cfg(feature = "genicam")]
    drop(camera);
    #[cfg(not(feature = "genicam"))]
    let _ = camera;
    rig.shutdown();
    Ok(())
}

/// The object's motion `--trajectory` asks for.
fn object_motion(args: &ServeArgs) -> Result<Trajectory, ServeError> {
    let bad = |e: zfocus_hil_sim::camera::CameraError| ServeError::Camera(e.to_string());
    match args.trajectory.as_str() {
        "static" => Ok(Trajectory::Static { z_um: 0.0 }),
        "sine" => Trajectory::sine(0.0, args.amplitude_um, args.period_s).map_err(bad),
        "triangle" => {
            let t = Trajectory::Triangle {
                center_um: 0.0,
                amplitude_um: args.amplitude_um,
                period_s: args.period_s,
            };
            t.validate().map_err(bad)?;
            Ok(t)
        }
        other => Err(ServeError::Camera(format!(
            "--trajectory {other:?}: expected static, sine or triangle"
        ))),
    }
}

#[cfg(feature = "genicam")]
type ServedCamera = zfocus_hil_sim::gige::GigeServer;
#[cfg(not(feature = "genicam"))]
type ServedCamera = ();

/// The scene and motion `--camera` asks for, checked before anything starts.
fn camera_plan(
    args: &ServeArgs,
) -> Result<Option<(zfocus_hil_sim::camera::Scene, Trajectory)>, ServeError> {
    let Some(kind) = args.camera.as_deref() else {
        return Ok(None);
    };
    if kind != "gige" {
        return Err(ServeError::Camera(format!(
            "--camera {kind:?}: the only camera kind is gige (a GigE Vision camera)"
        )));
    }
    let scene = zfocus_hil_sim::camera::Scene::by_name(&args.scene)
        .map_err(|e| ServeError::Camera(format!("--scene: {e}")))?;
    if scene.takes_pose() {
        return Err(ServeError::Camera(format!(
            "--scene {}: the served camera shows the platforms and the pipette (a robot's pose is not served)",
            args.scene
        )));
    }
    Ok(Some((scene, object_motion(args)?)))
}

/// `--camera-sensor WxH`.
#[cfg(feature = "genicam")]
fn sensor_px(arg: Option<&str>) -> Result<Option<(u32, u32)>, ServeError> {
    let Some(a) = arg else { return Ok(None) };
    let parsed = a
        .to_lowercase()
        .split_once('x')
        .and_then(|(w, h)| Some((w.trim().parse::<u32>().ok()?, h.trim().parse::<u32>().ok()?)));
    match parsed {
        Some(wh) => Ok(Some(wh)),
        None => Err(ServeError::Camera(format!(
            "--camera-sensor {a:?}: expected WIDTHxHEIGHT in pixels, e.g. 2048x2048"
        ))),
    }
}

/// Starts the camera of `plan`, and prints its id.
fn serve_camera(
    args: &ServeArgs,
    plan: Option<(zfocus_hil_sim::camera::Scene, Trajectory)>,
    rig: &SimRig,
) -> Result<Option<ServedCamera>, ServeError> {
    let Some((scene, object)) = plan else {
        return Ok(None);
    };
    #[cfg(feature = "genicam")]
    {
        let server = zfocus_hil_sim::gige::GigeServer::start(
            rig.clock(),
            zfocus_hil_sim::gige::GigeConfig {
                scene,
                object,
                seed: args.seed,
                interface: args.camera_interface.clone(),
                serial: args.camera_serial.clone(),
                sensor_px: sensor_px(args.camera_sensor.as_deref())?,
            },
        )
        .map_err(|e| ServeError::Camera(e.to_string()))?;
        let mut out = std::io::stdout().lock();
        writeln!(out, "camera: gige:{}", server.id())
            .and_then(|()| out.flush())
            .map_err(|source| SimError::Io {
                doing: "printing the camera id",
                source,
            })?;
        Ok(Some(server))
    }
    #[cfg(not(feature = "genicam"))]
    {
        let _ = (args, rig, scene, object);
        Ok(None)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(args: &[&str]) -> ServeArgs {
        let mut all = vec!["zfocus-sim", "serve"];
        all.extend_from_slice(args);
        match Cli::try_parse_from(all).unwrap().command {
            Cmd::Serve(a) => a,
        }
    }

    #[test]
    fn defaults_are_a_perfect_link_homed_at_mid() {
        let c = parse(&[]).to_config().unwrap();
        assert_eq!(c.seed, 1);
        assert_eq!(c.boot, BootState::HomedAtMid);
        assert_eq!(c.clock, ClockMode::RealTime);
        assert!(c.link_faults.to_controller.is_none() && c.link_faults.to_host.is_none());
        assert_eq!(c.busy_poll, std::time::Duration::ZERO);
    }

    #[test]
    fn busy_poll_is_given_in_microseconds_and_bounded() {
        let c = parse(&["--busy-poll-us", "250"]).to_config().unwrap();
        assert_eq!(c.busy_poll, std::time::Duration::from_micros(250));
        let c = parse(&["--busy-poll-us", "10000"]).to_config().unwrap();
        assert_eq!(c.busy_poll, std::time::Duration::from_millis(10));
        let msg = parse(&["--busy-poll-us", "10001"])
            .to_config()
            .unwrap_err()
            .to_string();
        assert!(msg.starts_with("--busy-poll-us 10001 is too long"), "{msg}");
        assert!(Cli::try_parse_from(["zfocus-sim", "serve", "--busy-poll-us", "-1"]).is_err());
    }

    #[test]
    fn rates_apply_to_both_directions_and_are_validated() {
        let c = parse(&[
            "--seed",
            "7",
            "--fresh",
            "--corrupt",
            "0.01",
            "--drop",
            "0.002",
        ])
        .to_config()
        .unwrap();
        assert_eq!(c.seed, 7);
        assert_eq!(c.boot, BootState::Fresh);
        assert_eq!(c.link_faults.to_host.corrupt, 0.01);
        assert_eq!(c.link_faults.to_controller.drop, 0.002);
        let err = parse(&["--corrupt", "1.5"]).to_config().unwrap_err();
        let msg = err.to_string();
        assert!(msg.contains("--corrupt") && msg.contains("0..=1"), "{msg}");
        assert!(parse(&["--drop", "NaN"]).to_config().is_err());
        let err = parse(&["--delay", "0.1", "--max-delay-us", "0"])
            .to_config()
            .unwrap_err();
        assert!(err.to_string().contains("--max-delay-us"), "{err}");
        assert!(Cli::try_parse_from(["zfocus-sim", "serve", "--drop", "lots"]).is_err());
    }

    #[test]
    fn emulate_takes_a_comma_list_or_the_flag_twice_in_order() {
        use DeviceKind::*;
        assert!(parse(&[]).devices().unwrap().is_empty());
        assert_eq!(parse(&["--emulate", "mp285"]).devices().unwrap(), [Mp285]);
        assert_eq!(
            parse(&["--emulate", "pi-e709,mp285"]).devices().unwrap(),
            [PiE709, Mp285]
        );
        assert_eq!(
            parse(&["--emulate", "mpc200", "--emulate", "pi-e709"])
                .devices()
                .unwrap(),
            [Mpc200, PiE709]
        );
    }

    #[test]
    fn emulate_errors_name_the_unknown_device_or_the_refused_pair() {
        let msg = parse(&["--emulate", "pi-e709,e727"])
            .devices()
            .unwrap_err()
            .to_string();
        assert!(
            msg.starts_with("--emulate \"e727\": unknown device"),
            "{msg}"
        );
        let msg = parse(&["--emulate", "mp285,mpc200"])
            .devices()
            .unwrap_err()
            .to_string();
        assert!(
            msg.starts_with("--emulate mp285,mpc200: cannot emulate"),
            "{msg}"
        );
        assert!(msg.contains("would both drive the manipulator"), "{msg}");
        let msg = parse(&["--emulate", "pi-e709", "--emulate", "pi-e709"])
            .devices()
            .unwrap_err()
            .to_string();
        assert!(msg.contains("both drive the piezo"), "{msg}");
        let msg = parse(&["--emulate", "pi-e709,mp285,mpc200"])
            .devices()
            .unwrap_err()
            .to_string();
        assert!(msg.contains("3 devices given"), "{msg}");
        assert!(matches!(
            parse(&["--fresh", "--emulate", "mp285"]).devices(),
            Err(ServeError::EmulateFresh)
        ));
    }

    #[test]
    fn one_port_prints_one_line_and_two_print_the_first_then_each_by_kind() {
        let paths = ["/dev/pts/4".to_string(), "/dev/pts/5".to_string()];
        assert_eq!(port_lines(&[], &paths[..1]), ["port: /dev/pts/4"]);
        assert_eq!(
            port_lines(&[DeviceKind::Mp285], &paths[..1]),
            ["port: /dev/pts/4"]
        );
        assert_eq!(
            port_lines(&[DeviceKind::PiE709, DeviceKind::Mp285], &paths),
            [
                "port: /dev/pts/4",
                "port pi-e709: /dev/pts/4",
                "port mp285: /dev/pts/5"
            ]
        );
    }
}
