//! `zfocus camera list | info | grab`: live GenICam cameras (GigE Vision, USB3 Vision)
//! through aravis. Needs the `genicam` build; without it each subcommand says how to
//! get one.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Args, Subcommand};

use crate::cli::common::genicam::GenicamArgs;
#[cfg(not(feature = "genicam"))]
use crate::cli::common::genicam::NOT_BUILT;
#[cfg(feature = "genicam")]
use crate::cli::common::genicam::{gige_id, settings};
#[cfg(not(feature = "genicam"))]
use crate::cli::common::print_error;
#[cfg(feature = "genicam")]
use crate::cli::common::run_command;

/// `long_about` of `zfocus camera`.
pub const CAMERA_ABOUT: &str = "\
Live GenICam cameras: GigE Vision, and USB3 Vision through the same library (aravis).

  zfocus camera list                      every camera found (GigE Vision discovery on every
                                          network interface, USB3 Vision on the bus)
  zfocus camera info --camera gige[:ID]   model, serial, sensor, pixel formats, ranges
  zfocus camera grab --camera gige[:ID] --count 50 --out g.tif
                                          a multi-page TIFF, and g.csv beside it with each
                                          frame's camera timestamp, arrival and exposure time

`gige` alone takes the only camera found (an error names them if there are several);
`gige:ID` names one by its id, physical id (MAC) or address, as `camera list` prints them.
The same --camera gige[:ID] drives `calibrate --port` and `track --port`.

Camera settings (each checked against the camera's range before acquisition starts):
--camera-roi x,y,w,h, --binning BxB, --pixel-format (Mono8, Mono10, Mono12,
Mono12Packed, Mono12p, Mono16), --exposure-us, --gain, --fps, --trigger SOURCE (a hardware
trigger line such as Line1: the camera exposes on each edge).

Needs a build with `--features genicam` (libaravis 0.8: apt-get install libaravis-dev
libusb-1.0-0-dev). `zfocus-sim serve --camera gige` serves the simulated rig's camera as
a GigE Vision camera on loopback, to try all of this without hardware.";

/// `zfocus camera`.
#[derive(Debug, Args)]
pub struct CameraArgs {
    #[command(subcommand)]
    pub command: CameraCommand,
}

/// The subcommands.
#[derive(Debug, Subcommand)]
pub enum CameraCommand {
    /// List every GenICam camera found.
    List {
        /// Print exactly one JSON object: {"cameras": [...]}.
        #[arg(long)]
        json: bool,
    },
    /// Describe one camera: model, serial, sensor, region, pixel formats, ranges.
    Info {
        /// The camera: gige (the only one found) or gige:ID.
        #[arg(long, value_name = "gige[:ID]")]
        camera: String,
        /// Print exactly one JSON object.
        #[arg(long)]
        json: bool,
    },
    /// Grab frames into a multi-page TIFF, with their times in a CSV beside it.
    Grab(GrabArgs),
}

/// `zfocus camera grab`.
#[derive(Debug, Args)]
pub struct GrabArgs {
    /// The camera: gige (the only one found) or gige:ID.
    #[arg(long, value_name = "gige[:ID]")]
    pub camera: String,
    /// Frames to grab.
    #[arg(long, default_value_t = 10, value_name = "N")]
    pub count: usize,
    /// The TIFF stack to write (.tif or .tiff); the CSV goes beside it (same name, .csv).
    #[arg(long, value_name = "PATH")]
    pub out: PathBuf,
    /// Replace the TIFF and the CSV if they exist.
    #[arg(long)]
    pub force: bool,
    /// Frame rate, frames/s (free-running; the camera's own if not given).
    #[arg(long, value_name = "FPS")]
    pub fps: Option<f64>,
    #[command(flatten)]
    pub settings: GenicamArgs,
    /// Print exactly one JSON object.
    #[arg(long)]
    pub json: bool,
}

#[cfg(feature = "genicam")]
mod live {
    use std::io::Write as _;

    use anyhow::Context as _;
    use zfocus::camera::genicam::{self, GenicamSettings};
    use zfocus::frames::write::{csv_number, CsvWriter, ImageJMeta, StackAxis, TiffStackWriter};
    use zfocus::outfile::Outputs;

    use super::GrabArgs;

    pub fn list(json: bool) -> anyhow::Result<bool> {
        let cameras = genicam::list();
        if json {
            println!("{}", serde_json::json!({ "cameras": cameras }));
        } else if cameras.is_empty() {
            println!("no GenICam camera found");
        } else {
            for c in &cameras {
                println!(
                    "gige:{}  {} {}  {} at {} (physical id {})",
                    c.id, c.vendor, c.model, c.protocol, c.address, c.physical_id
                );
            }
        }
        Ok(true)
    }

    pub fn info(id: Option<&str>, json: bool) -> anyhow::Result<bool> {
        let d = genicam::info(id)?;
        if json {
            println!("{}", serde_json::to_string(&d)?);
            return Ok(true);
        }
        let range = |r: Option<[f64; 3]>, unit: &str| match r {
            Some([p, lo, hi]) => format!("{p} {unit} (camera takes {lo}..={hi})"),
            None => "not offered".into(),
        };
        let mut o = std::io::stdout().lock();
        writeln!(o, "camera:        gige:{}", d.id)?;
        writeln!(
            o,
            "model:         {} {} (serial {}, {})",
            d.vendor, d.model, d.serial, d.protocol
        )?;
        writeln!(
            o,
            "sensor:        {} x {} px",
            d.sensor_px[0], d.sensor_px[1]
        )?;
        writeln!(
            o,
            "region:        {},{},{},{} (binning {}x{})",
            d.region.x, d.region.y, d.region.width, d.region.height, d.binning[0], d.binning[1]
        )?;
        writeln!(
            o,
            "pixel format:  {} (offers {})",
            d.pixel_format,
            d.pixel_formats.join(", ")
        )?;
        writeln!(o, "exposure:      {}", range(d.exposure_us, "us"))?;
        writeln!(o, "gain:          {}", range(d.gain, ""))?;
        writeln!(o, "frame rate:    {}", range(d.frame_rate, "frames/s"))?;
        writeln!(
            o,
            "triggers:      {}",
            if d.trigger_sources.is_empty() {
                "none".to_owned()
            } else {
                d.trigger_sources.join(", ")
            }
        )?;
        Ok(true)
    }

    pub fn grab(
        a: &GrabArgs,
        id: Option<&str>,
        settings: &GenicamSettings,
    ) -> anyhow::Result<bool> {
        let csv_path = a.out.with_extension("csv");
        let mut camera = genicam::GenicamCamera::open(id, settings)?;
        let interval = settings.frame_rate.map_or(0.0, |f| 1.0 / f);
        let mut tiff = TiffStackWriter::create(
            &a.out,
            Some(ImageJMeta {
                frames: a.count,
                axis: StackAxis::Time {
                    interval_s: interval,
                },
                pixel_um: None,
            }),
        )?;
        let mut csv = CsvWriter::create(
            &csv_path,
            &[
                "frame",
                "frame_id",
                "time_s",
                "camera_timestamp_ns",
                "arrival_ns",
                "exposure_ns",
            ],
        )?;
        let started = std::time::Instant::now();
        let (mut first_ns, mut last_ns) = (None, 0u64);
        for i in 0..a.count {
            if zfocus::interrupt::requested().is_some() {
                anyhow::bail!(
                    "interrupted after {i} of {} frames; nothing written",
                    a.count
                );
            }
            let g = camera
                .grab()
                .with_context(|| format!("frame {i} of {}", a.count))?;
            first_ns.get_or_insert(g.exposure_ns);
            last_ns = g.exposure_ns;
            tiff.write(&g.frame)?;
            csv.write_row(&[
                i.to_string(),
                g.frame_id.to_string(),
                csv_number(g.frame.timestamp_s),
                g.camera_ns.to_string(),
                g.arrival_ns.to_string(),
                g.exposure_ns.to_string(),
            ])?;
        }
        let wall = started.elapsed().as_secs_f64();
        camera.stop();
        let counters = camera.counters();
        let format = camera.pixel_format();
        tiff.finish()?;
        csv.finish()?;
        let rate = a.count as f64 / wall.max(1e-9);
        // The camera's own rate, from its exposures: below the one asked for, the camera
        // (or its link) cannot keep up, whatever it accepted as a setting.
        let camera_rate = first_ns
            .filter(|_| a.count > 1)
            .map(|f| (a.count - 1) as f64 / (last_ns.saturating_sub(f) as f64 * 1e-9).max(1e-9));
        let short = match (settings.frame_rate, camera_rate) {
            (Some(asked), Some(got)) if got < RATE_REACHED * asked => Some((asked, got)),
            _ => None,
        };
        if a.json {
            println!(
                "{}",
                serde_json::json!({
                    "camera": format!("gige:{}", id.unwrap_or("")),
                    "frames": a.count,
                    "pixel_format": format.name(),
                    "out": a.out,
                    "csv": csv_path,
                    "wall_s": wall,
                    "frames_per_s": rate,
                    "camera_frames_per_s": camera_rate,
                    "rate_not_reached": short.is_some(),
                    "stream": counters,
                })
            );
        } else {
            println!(
                "{} frames ({format}) in {wall:.2} s ({rate:.1} frames/s); {} incomplete dropped, {} never arrived\nwrote {} and {}",
                a.count,
                counters.incomplete,
                counters.missed,
                a.out.display(),
                csv_path.display()
            );
        }
        if let (Some((asked, got)), false) = (short, a.json) {
            eprintln!(
                "note: asked for {asked} frames/s and the camera exposed {got:.1} frames/s: it (or its link) cannot keep up at this size and format; lower --fps, the region or the bit depth"
            );
        }
        Ok(true)
    }

    /// Below this fraction of the asked frame rate, `grab` says the rate was not reached.
    const RATE_REACHED: f64 = 0.9;

    /// Checks the outputs of `grab` before the camera is opened.
    pub fn check_grab(a: &GrabArgs) -> anyhow::Result<()> {
        let ext = a.out.extension().and_then(|e| e.to_str()).unwrap_or("");
        if !matches!(ext, "tif" | "tiff") {
            anyhow::bail!("--out {}: expected a .tif or .tiff file", a.out.display());
        }
        let mut outputs = Outputs::new(a.force);
        outputs.check_file(&a.out)?;
        outputs.check_file(&a.out.with_extension("csv"))?;
        Ok(())
    }
}

/// Runs `zfocus camera`.
pub fn main(args: CameraArgs, usage: u8) -> ExitCode {
    #[cfg(feature = "genicam")]
    {
        match args.command {
            CameraCommand::List { json } => {
                run_command(json, usage, || Ok(()), |_| live::list(json))
            }
            CameraCommand::Info { camera, json } => run_command(
                json,
                usage,
                || gige_id(&camera),
                |id| live::info(id.as_deref(), json),
            ),
            CameraCommand::Grab(a) => run_command(
                a.json,
                usage,
                || {
                    if a.count == 0 {
                        anyhow::bail!("--count 0: grab at least one frame");
                    }
                    let id = gige_id(&a.camera)?;
                    let settings = settings(&a.settings, a.fps)?;
                    live::check_grab(&a)?;
                    Ok((id, settings))
                },
                |(id, settings)| live::grab(&a, id.as_deref(), settings),
            ),
        }
    }
    #[cfg(not(feature = "genicam"))]
    {
        let json = match &args.command {
            CameraCommand::List { json } | CameraCommand::Info { json, .. } => *json,
            CameraCommand::Grab(a) => a.json,
        };
        print_error(NOT_BUILT, json);
        ExitCode::from(usage)
    }
}
