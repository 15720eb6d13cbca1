//! What the commands that take `--camera gige[:ID]` share: the camera's settings as
//! flags ([`GenicamArgs`]), the id, and (with the `genicam` feature) their validation
//! into the library's [`zfocus::camera::genicam::GenicamSettings`].

use clap::Args;

/// The camera settings every command with `--camera gige[:ID]` takes.
#[derive(Debug, Clone, Args, Default)]
pub struct GenicamArgs {
    /// The camera's region of interest: x,y,width,height in (binned) sensor pixels.
    #[arg(long, value_name = "x,y,w,h")]
    pub camera_roi: Option<String>,
    /// Binning, horizontal x vertical, e.g. 2x2.
    #[arg(long, value_name = "BxB")]
    pub binning: Option<String>,
    /// Pixel format: Mono8, Mono10, Mono12, Mono12Packed, Mono12p or Mono16 (default: the
    /// camera's, if the host reads it, else its deepest monochrome one).
    #[arg(long, value_name = "FORMAT")]
    pub pixel_format: Option<String>,
    /// Exposure time, us.
    #[arg(long, value_name = "US")]
    pub exposure_us: Option<f64>,
    /// Gain, in the camera's unit (dB on most).
    #[arg(long, value_name = "G")]
    pub gain: Option<f64>,
    /// Hardware trigger source (e.g. Line1): the camera exposes on each edge.
    #[arg(long, value_name = "SOURCE")]
    pub trigger: Option<String>,
}

/// Where a loop runs on a real rig (`track`, `autofocus`, `servo`): the controller's
/// serial port and the live camera, with its settings.
#[derive(Debug, Clone, Args, Default)]
pub struct LiveRigArgs {
    /// Run on the controller on this serial port, with a live camera (--camera
    /// gige[:ID], the `genicam` build).
    #[arg(long, value_name = "PATH")]
    pub port: Option<String>,
    /// Instead of --port (`autofocus`, `track`): a vendor piezo controller, pi-gcs:PATH (PI E-709,
    /// E-727, E-753 over GCS 2); the depth filter and the focus lock then run in the host.
    #[arg(long, value_name = "KIND:PATH")]
    pub piezo: Option<String>,
    /// Instead of --port (`autofocus`, `track`): a vendor manipulator controller, mp285:PATH or
    /// mpc200:PATH (Sutter).
    #[arg(long, value_name = "KIND:PATH")]
    pub manipulator: Option<String>,
    /// A rig file naming the controllers and the camera (see README "Rig files"):
    /// `port = "PATH"`, or `piezo = "KIND:PATH"` and `manipulator = "KIND:PATH"`, and
    /// `camera = "gige[:ID]"`. Flags given here win over it, key by key.
    #[arg(long = "rig", value_name = "FILE")]
    pub rig_file: Option<std::path::PathBuf>,
    /// With --port (or --piezo/--manipulator): the live camera, gige (the only GenICam
    /// camera found) or gige:ID (see `zfocus camera list`).
    #[arg(long, value_name = "gige[:ID]")]
    pub camera: Option<String>,
    /// With --camera: its settings.
    #[command(flatten)]
    pub genicam: GenicamArgs,
}

impl LiveRigArgs {
    /// Fills in what `--rig FILE` names and no flag did (refused with `--sim`, whose rig
    /// is the simulated one).
    pub fn apply_rig_file(&mut self, sim: bool) -> anyhow::Result<()> {
        let Some(path) = &self.rig_file else {
            return Ok(());
        };
        if sim {
            anyhow::bail!(
                "--rig {} names a real rig; it excludes --sim",
                path.display()
            );
        }
        let file = zfocus::rig_file::RigFile::read(path)?;
        file.fill(
            &mut self.port,
            &mut self.piezo,
            &mut self.manipulator,
            &mut self.camera,
        );
        Ok(())
    }

    /// Whether vendor controllers were named (`--piezo`, `--manipulator`).
    pub fn vendor(&self) -> bool {
        self.piezo.is_some() || self.manipulator.is_some()
    }

    /// Refuses `--piezo`/`--manipulator` for a `command` that does not run on vendor
    /// controllers yet.
    pub fn no_vendor(&self, command: &str) -> anyhow::Result<()> {
        if self.vendor() {
            anyhow::bail!(
                "{command} does not run on vendor controllers yet (--piezo/--manipulator): `zfocus stage`, `autofocus` and `track` do"
            );
        }
        Ok(())
    }

    /// The rig `command` runs on: `Some(live())` with --port, `None` with --sim (where
    /// camera settings are refused); without either, an error naming both (`needs`:
    /// what a live run needs besides, e.g. " --model FILE").
    pub fn select<T>(
        &self,
        sim: bool,
        command: &str,
        needs: &str,
        live: impl FnOnce() -> anyhow::Result<T>,
    ) -> anyhow::Result<Option<T>> {
        if self.vendor() {
            if self.port.is_some() || sim {
                anyhow::bail!(
                    "--piezo and --manipulator name vendor controllers; they exclude --sim and --port"
                );
            }
            return live().map(Some);
        }
        if self.camera.is_some() && self.port.is_none() {
            anyhow::bail!("--camera is the live camera of a real rig: it needs --port PATH (or --piezo/--manipulator)");
        }
        match &self.port {
            Some(_) => live().map(Some),
            None if !sim => anyhow::bail!(
                "{command} needs a rig: --sim (the simulated one) or --port PATH --camera gige[:ID]{needs} (a controller and a live camera)"
            ),
            None if self.genicam.any() => anyhow::bail!(SETTINGS_ARE_LIVE),
            None => Ok(None),
        }
    }
}

impl GenicamArgs {
    /// Whether any camera setting was given (they are for a live camera only).
    pub fn any(&self) -> bool {
        self.camera_roi.is_some()
            || self.binning.is_some()
            || self.pixel_format.is_some()
            || self.exposure_us.is_some()
            || self.gain.is_some()
            || self.trigger.is_some()
    }

    /// The frame rate to set on the camera for a command whose `--fps` has a default:
    /// none with `--trigger` (the trigger paces the frames; `--fps` then only describes
    /// their rate to the loop).
    #[cfg(feature = "genicam")]
    pub fn frame_rate(&self, fps: f64) -> Option<f64> {
        self.trigger.is_none().then_some(fps)
    }
}

/// What a command on the simulated rig says to camera settings.
pub const SETTINGS_ARE_LIVE: &str = "the camera settings (--camera-roi, --binning, \
     --pixel-format, --exposure-us, --gain, --trigger) are for a live camera on --port";

/// `gige` or `gige:ID` as the camera id to open (`None`: the only one).
pub fn gige_id(arg: &str) -> anyhow::Result<Option<String>> {
    match arg.split_once(':') {
        None if arg == "gige" => Ok(None),
        Some(("gige", id)) if !id.is_empty() => Ok(Some(id.to_owned())),
        _ => anyhow::bail!(
            "--camera {arg:?}: expected gige (the only GenICam camera found) or gige:ID \
             (see `zfocus camera list`)"
        ),
    }
}

/// What a command says when a live camera is asked of a build without one.
#[cfg(not(feature = "genicam"))]
pub const NOT_BUILT: &str = "this zfocus was built without live-camera support: rebuild with \
     `cargo build --release --features genicam` (needs libaravis 0.8: apt-get install \
     libaravis-dev libusb-1.0-0-dev; see README \"Live cameras\")";

#[cfg(feature = "genicam")]
mod validate {
    use anyhow::Context as _;
    use zfocus::camera::genicam::{GenicamSettings, Region};
    use zfocus::camera::pixels::PixelFormat;

    use super::GenicamArgs;

    fn parse_list<const N: usize>(flag: &str, s: &str, sep: char) -> anyhow::Result<[u32; N]> {
        let parts: Vec<&str> = s.split(sep).map(str::trim).collect();
        let values: Result<Vec<u32>, _> = parts.iter().map(|p| p.parse::<u32>()).collect();
        match values {
            Ok(v) if v.len() == N => {
                let mut out = [0; N];
                out.copy_from_slice(&v);
                Ok(out)
            }
            _ => anyhow::bail!("{flag} {s:?}: expected {N} whole numbers separated by {sep:?}"),
        }
    }

    /// The settings `a` and `fps` ask for, validated (before the camera is opened).
    pub fn settings(a: &GenicamArgs, fps: Option<f64>) -> anyhow::Result<GenicamSettings> {
        let region = match &a.camera_roi {
            Some(s) => {
                let [x, y, width, height] = parse_list::<4>("--camera-roi", s, ',')?;
                if width == 0 || height == 0 {
                    anyhow::bail!("--camera-roi {s}: width and height must be above 0");
                }
                Some(Region {
                    x,
                    y,
                    width,
                    height,
                })
            }
            None => None,
        };
        let binning = match &a.binning {
            Some(s) => {
                let [bx, by] = parse_list::<2>("--binning", &s.to_lowercase(), 'x')?;
                if bx == 0 || by == 0 {
                    anyhow::bail!("--binning {s}: each factor must be at least 1");
                }
                Some((bx, by))
            }
            None => None,
        };
        let pixel_format = match &a.pixel_format {
            Some(s) => Some(PixelFormat::from_name(s).with_context(|| {
                format!(
                    "--pixel-format {s:?}: expected one of {}",
                    zfocus::camera::pixels::ALL.map(|f| f.name()).join(", ")
                )
            })?),
            None => None,
        };
        for (flag, v) in [("--exposure-us", a.exposure_us), ("--fps", fps)] {
            if let Some(v) = v {
                if !(v.is_finite() && v > 0.0) {
                    anyhow::bail!("{flag} {v}: expected a number above 0");
                }
            }
        }
        if let Some(g) = a.gain {
            if !g.is_finite() {
                anyhow::bail!("--gain {g}: expected a finite number");
            }
        }
        if a.trigger.is_some() && fps.is_some() {
            anyhow::bail!("--trigger and --fps: a triggered camera exposes on the trigger's edges; drop --fps");
        }
        Ok(GenicamSettings {
            region,
            binning,
            pixel_format,
            exposure_us: a.exposure_us,
            gain: a.gain,
            frame_rate: fps,
            trigger: a.trigger.clone(),
            buffers: 0,
        })
    }
}

#[cfg(feature = "genicam")]
pub use validate::settings;

/// Refuses a depth model calibrated on frames of another bit depth than `camera`
/// delivers (focus measures scale with the pixel values: an 8-bit model on Mono16
/// frames answered its prior mean with confidence). A model that does not record its
/// bit depth (an older zfocus) passes, with a note unless `quiet`.
#[cfg(feature = "genicam")]
pub fn check_bit_depth(
    camera: &zfocus::camera::genicam::GenicamCamera,
    model_bits: Option<u8>,
    quiet: bool,
) -> anyhow::Result<()> {
    let camera_bits = camera.pixel_format().bit_depth().max(8);
    match model_bits {
        Some(bits) if bits != camera_bits => anyhow::bail!(
            "the model was calibrated on {bits}-bit frames and the camera delivers {camera_bits}-bit ones ({}): focus measures scale with the pixel values, so calibrate with this pixel format, or set --pixel-format to the model's",
            camera.pixel_format()
        ),
        None if !quiet => eprintln!(
            "note: the model does not record the bit depth it was calibrated on (an older zfocus); the camera delivers {camera_bits}-bit frames ({}): they must match",
            camera.pixel_format()
        ),
        _ => {}
    }
    Ok(())
}
