//! `zfocus track`'s command line: its help text and arguments.

use std::path::PathBuf;

use clap::Args;

/// `long_about` of `zfocus track`.
pub const TRACK_ABOUT: &str = "\
Track a moving object's depth on the simulated rig (paper 1's experiment): the
object moves in z along --trajectory; every frame is rendered at the true object
and piezo positions at its exposure time, measured (focus measures + the GPR
model), and sent to the controller as a Measurement stamped with the exposure
time; the controller's Kalman filter fuses it. The rig runs on its virtual clock,
so --fps is honoured exactly whatever this machine's speed.

Without --lock the piezo stays put and the output compares the raw GPR depth and
the fused estimate with the truth. With --lock the controller's focus lock moves
the piezo to hold the object at --target-um of defocus; the output adds the RMS
residual defocus after lock, the time to lock and the number of lock losses.

The GPR model: --model FILE (from `zfocus calibrate`, calibrated on the same
scene and frame size), or, without it, a calibration sweep of the rig's piezo
over +-3 um in 0.01 um steps with four features (entropy, laplacian_variance,
modified_laplacian, tenengrad), with 5-fold cross-validation, done first.

The measurement's variance is (sigma x --sigma-scale)^2, sigma being the GPR's
predictive sigma. With `auto` (the default) the scale is the model's cross-validated
RMS of residual / sigma: the GP's sigma includes its fitted noise level and is
several times the real error on these smooth focus curves, which would make the
filter trust the measurements too little and lag the motion.

Robots (--scene robot-a|robot-b; paper 1, Fig. 5) and --estimator:
  gpr     the GPR of one pose (--gpr-pose, default the 10-degree grid pose nearest to
          --pitch-deg/--roll-deg) from the focus measures, sent as absolute depths.
  cnn     the CNN's depth level (--cnn-model, default models/SCENE.onnx), absolute, variance
          spread^2 + width^2/12 (--cnn-depth level: the class centre, paper 1's z_d; mean:
          the probability-weighted mean).
  hybrid  each frame both rows of paper 1's eq. 11: the CNN's depth level (absolute) and
          the depth increment since the previous frame of the GPR that the CNN's pose
          selects (an Increment measurement; its sigma from the GPR's joint posterior of
          the two frames, eq. 9, times --increment-sigma-scale). An increment is dropped
          when its pose model's absolute depth, at this frame or the previous one, is more
          than --increment-gate sigmas from the CNN's (the model folds near focus when the
          robot is a few degrees from its pose). The controller's Kalman filter (eq. 10)
          fuses them.
The robot sits at --pitch-deg/--roll-deg, anywhere, not only on the CNN's 10-degree grid.
The pose-keyed GPRs come from --gpr-set SET (from `zfocus calibrate --pose pitchP_rollR
--add-to SET`); a pose the set lacks is calibrated when first needed by a few-shot sweep
of a separate simulated rig at that pose (+-5 um in 0.05 um steps, all nine focus
measures) and written back to SET. --compare replays all three estimators through the
controller's filter (the firmware's own code) on the same frames and prints their RMSEs
side by side. Platforms take --estimator gpr only (there is no platform CNN).

The simulated rig's piezo rides on the manipulator's z (a coarse/fine focus drive). When
the lock wants the piezo within the offload band of either end of its 100 um (10 um on
the simulated rig, off in the board's firmware; --offload-band-um sets it),
the controller moves the manipulator to bring the piezo back to mid-travel and walks the
piezo back against each of its steps, so the object stays in focus while it climbs far
beyond the piezo's reach (--trajectory ramp: up by --amplitude-um at --rate-um-per-s,
--hold-s at the top, and back). The output adds the handovers (each with the true
residual within 1 s), the manipulator's travel, and the time the lock spent Saturated:
the object beyond reach while the manipulator cannot help (not homed, faulted, at its
limit), the piezo holding at its limit until the object comes back.

Output (--out): frame,time_s,truth_um,raw_um,raw_sigma_um,fused_um,fused_sigma_um,
piezo_um,status,lock,manipulator_um,settled_um (raw_sigma_um is the scaled sigma that was
sent; for cnn and hybrid raw_um is the CNN's depth; piezo_um is the focus drive: the piezo
plus the manipulator's travel since the start; status is fused, the filter's rejection
(outlier, ...) or out_of_range, a depth from beyond the model's calibration, sent with the
GP's own sigma ten times over; fused_um is what the controller knew on the
frame, settled_um the estimate once the gate's verdict is settled: a rejection that the
filter's estimate on the next frame confirmed as motion, a step, settles at its measurement).

On a real rig (--port PATH --camera gige[:ID], the `genicam` build): the controller on
the port, the live camera's frames, and --model FILE (a GPR calibrated on this camera
with the object still: `zfocus calibrate --port PATH --camera gige`). The object moves
as it does (the motion flags describe the simulated one and are not used); each frame's
measurement is stamped with its exposure on the controller's clock (the camera's
timestamps mapped through the host's clock). The figures are what the camera saw: the
estimated residual under the lock, and the latency from exposure to the measurement
leaving the host; plus the stream's lost, incomplete and skipped frames. A camera that
stalls or goes away ends the run with the lock released and the piezo stopped.

Example:
  zfocus track --sim --scene platform-a --trajectory sine --amplitude-um 2 --period-s 5 --duration-s 30 --json
  zfocus track --sim --trajectory sine --amplitude-um 0.5 --period-s 5 --drift-um-per-s 1 --fps 100 --start-um 2 --lock --out trace.csv --report report/
  zfocus track --sim --scene platform-a --trajectory ramp --amplitude-um 300 --rate-um-per-s 5 --fps 100 --lock --json
  zfocus track --sim --scene robot-a --estimator hybrid --compare --pitch-deg 7 --roll-deg -4 --amplitude-um 3 --period-s 10 --duration-s 10 --process-noise 1e9 --gpr-set robot-a-gprs.json
  zfocus track --port /dev/ttyACM0 --camera gige --model model.json --fps 100 --duration-s 60 --lock --json";

/// `zfocus track`: the command line.
#[derive(Debug, Clone, Args)]
pub struct TrackArgs {
    /// Run on the simulated rig.
    #[arg(long, conflicts_with = "port")]
    pub sim: bool,
    /// A real rig: --port PATH --camera gige[:ID] and the camera's settings.
    #[command(flatten)]
    pub rig: crate::cli::common::genicam::LiveRigArgs,
    /// Scene: a static platform of paper 1 (platform-a, platform-b) or a microrobot
    /// (robot-a, robot-b).
    #[arg(long, default_value = "platform-a")]
    pub scene: String,
    /// What turns a frame into the controller's measurements (robots: any; platforms: gpr).
    #[arg(long, value_enum, default_value = "gpr")]
    pub estimator: crate::cli::common::estimator::EstimatorArg,
    /// The CNN and the comparison.
    #[command(flatten)]
    pub cnn: crate::cli::common::estimator::CnnArgs,
    /// Robots: a pose-keyed GPR model set (`zfocus calibrate --pose pitchP_rollR --add-to
    /// SET`). Poses it lacks are calibrated on the simulated rig when first needed and
    /// written back to it. Default: calibrate in memory.
    #[arg(long, value_name = "SET")]
    pub gpr_set: Option<PathBuf>,
    /// Robots: the pose of the gpr estimator's model (default: the 10-degree grid pose
    /// nearest to --pitch-deg / --roll-deg, the operator's nominal pose).
    #[arg(long, value_name = "LABEL")]
    pub gpr_pose: Option<String>,
    /// Robots: the robot's true out-of-plane pitch, degrees (any value; the CNN's classes
    /// and the GPRs' poses are 10 degrees apart).
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    pub pitch_deg: f64,
    /// Robots: the robot's true out-of-plane roll, degrees.
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    pub roll_deg: f64,
    /// The object's motion in z.
    #[arg(long, value_enum, default_value = "sine")]
    pub trajectory: crate::cli::common::TrajectoryArg,
    /// Amplitude of the motion, um.
    #[arg(long, default_value_t = 2.0)]
    pub amplitude_um: f64,
    /// Period of the sine or triangle, s.
    #[arg(long, default_value_t = 5.0)]
    pub period_s: f64,
    /// RMS step of the random walk per frame, um.
    #[arg(long, default_value_t = 0.02)]
    pub rms_step_um: f64,
    /// A steady drift added to the motion, um/s.
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    pub drift_um_per_s: f64,
    /// Defocus of the motion's centre at the start, um.
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    pub start_um: f64,
    /// Length of the run, s [default: 30; for --trajectory ramp, the climb, the hold and
    /// the return plus 2 s].
    #[arg(long = "duration-s", value_name = "S")]
    pub duration: Option<f64>,
    /// The run's length, s: --duration-s, or its default (set by [`TrackArgs::resolved`]).
    #[arg(skip)]
    pub duration_s: f64,
    /// The lock's offload band, um: within this distance of either end of the piezo's
    /// travel the controller hands the motion over to the manipulator the piezo rides on;
    /// 0 turns offload off. Default: the controller's (on for the simulated rig, whose
    /// piezo rides on the manipulator: 10 um; off in the board's firmware).
    #[arg(long, value_name = "UM")]
    pub offload_band_um: Option<f64>,
    /// Speed of an offload move of the manipulator, um/s (with --offload-band-um).
    #[arg(long, value_name = "UM_PER_S")]
    pub offload_speed_um_per_s: Option<f64>,
    /// Ramp: the speed of the climb and the return, um/s.
    #[arg(long, default_value_t = 5.0)]
    pub rate_um_per_s: f64,
    /// Ramp: the rest at the top before the return, s (`inf`: it climbs and stops).
    #[arg(long, default_value_t = 0.0)]
    pub hold_s: f64,
    /// Camera frame rate, frames/s.
    #[arg(long, default_value_t = 50.0)]
    pub fps: f64,
    /// Time from exposure to the measurement reaching the controller, ms.
    #[arg(long, default_value_t = 3.0)]
    pub latency_ms: f64,
    /// Engage the controller's focus lock.
    #[arg(long)]
    pub lock: bool,
    /// Defocus the lock holds, um.
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    pub target_um: f64,
    /// Platforms: a GPR model from `zfocus calibrate` (default: calibrate first on the rig).
    #[arg(long, value_name = "FILE")]
    pub model: Option<PathBuf>,
    /// Process noise of the depth filter, nm^2/s^3: the controller's, or on vendor
    /// controllers (--piezo) the host's, checked the same way.
    #[arg(long, value_name = "Q")]
    pub process_noise: Option<f32>,
    /// The controller's depth filter.
    #[command(flatten)]
    pub filter_model: crate::cli::common::trace::FilterModelArgs,
    /// The sigma a GPR depth is sent with, as the measurement's standard deviation:
    /// `input-noise` (the platforms' default) sends the model's measurement sigma, a floor
    /// plus the GP mean's gradient times the features' noise, calibrated at `zfocus
    /// calibrate` on the model's leave-one-out residuals, which follows the error frame by
    /// frame (for a model calibrated without it, as auto); `auto` (the robots' default:
    /// their pose models' few-shot sweeps were not measured with it) scales the GP's sigma
    /// by the model's cross-validated RMS of residual / sigma; a number scales it by that
    /// (1 sends the raw sigma).
    #[arg(long = "sigma-scale", value_name = "auto|input-noise|X")]
    pub sigma_scale_arg: Option<String>,
    /// Fraction of serial bytes corrupted (one bit flipped), each direction, e.g. 0.01.
    #[arg(long, default_value_t = 0.0)]
    pub corrupt: f64,
    /// Seed of the camera noise (and the random walk).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Per-frame trace CSV; refused if it exists, unless --force. With --family, a folder
    /// (made if missing) of one trace per trajectory, named as the table's rows
    /// (`sine-2um-5s.csv`, `random-walk-0.02um.csv`, ...).
    #[arg(long, value_name = "CSV")]
    pub out: Option<PathBuf>,
    /// Plots (PNG and SVG) into this folder.
    #[arg(long, value_name = "DIR")]
    pub report: Option<PathBuf>,
    /// Replace outputs that exist (--out, the plots of --report). An input (--model,
    /// --gpr-set) is never replaced, with or without --force.
    #[arg(long)]
    pub force: bool,
    /// Steps instead of --trajectory: a square wave between --start-um and --start-um + UM
    /// that switches every half --period-s (the family's steps are 0.5 um).
    #[arg(long, value_name = "UM", allow_negative_numbers = true)]
    pub steps_um: Option<f64>,
    /// The tracking benchmark: a family of trajectories (sines, triangles and random walks
    /// at several amplitudes and periods, 0.5 um steps; with --lock the lock's rows), one
    /// calibration for all, one table (or --json). --duration-s and --seed apply to each.
    #[arg(long)]
    pub family: bool,
    /// Report where each frame's time goes, from the frame being available to the host
    /// until the controller has applied the piezo command: locate, measure, CNN,
    /// estimate, encode, link, the controller's decode, filter and lock (the
    /// simulated rig's, on this machine's clock), the DAC write (with the measurement;
    /// a write that waited for the piezo's update tick shows that wait); median, p99 and
    /// max of each (`latency` in --json). For a 10 000-frame
    /// report at 50 frames/s: --duration-s 200.
    #[arg(long)]
    pub latency: bool,
    /// Busy-poll the link for up to US microseconds: while it waits for each answer,
    /// the host keeps reading the port without sleeping, then sleeps in poll for the
    /// rest of the try. An answer that comes within US is read without the wake-up of
    /// a sleeping thread (on a virtual machine, a large part of a pty round trip), at
    /// the cost of a busy core while it waits. 0 (the default) never spins; at most
    /// 10000.
    #[arg(long, value_name = "US", default_value_t = 0)]
    pub busy_poll_us: u32,
    /// Print one JSON object.
    #[arg(long)]
    pub json: bool,
}

impl TrackArgs {
    /// `--sigma-scale` as given, or the scene's default (`input-noise` on the platforms,
    /// `auto` on the robots).
    pub fn sigma_scale(&self) -> &str {
        match &self.sigma_scale_arg {
            Some(s) => s,
            None if self.scene.starts_with("platform") => "input-noise",
            None => "auto",
        }
    }

    /// The arguments with the run's length filled in: --duration-s, else 30 s, or for a
    /// ramp the whole climb and return (with the hold, when finite) plus 2 s.
    pub fn resolved(mut self) -> TrackArgs {
        self.duration_s = self.duration.unwrap_or_else(|| {
            let ramp = 2.0 * self.amplitude_um.abs() / self.rate_um_per_s;
            let ramp = ramp
                + if self.hold_s.is_finite() {
                    self.hold_s
                } else {
                    0.0
                };
            match self.trajectory {
                crate::cli::common::TrajectoryArg::Ramp if ramp.is_finite() => ramp + 2.0,
                _ => 30.0,
            }
        });
        self
    }
}
