//! Live GenICam cameras (GigE Vision, and USB3 Vision through the same library) through
//! aravis (libaravis 0.8, the `aravis` crate), behind the `genicam` feature.
//!
//! Owns: discovery ([`list`]), opening a camera by id and applying the settings a loop
//! asks for ([`GenicamSettings`]: region, binning, pixel format, exposure, gain, frame
//! rate, trigger), each checked against what the camera offers before acquisition
//! starts ([`GenicamError`] names the camera's range or list); the stream of frames as a
//! [`Camera`] for the library's loops, each frame stamped with the camera's timestamp
//! mapped onto the host's clock and, once synchronised with a controller
//! ([`GenicamCamera::sync_controller`]), onto the controller's ([`super::timebase`]);
//! and the faults of a real camera as [`CaptureError`]s: a stalled stream, incomplete
//! frames, a camera that went away.
//!
//! Not here: the pixel formats' layouts ([`super::pixels`]), the clock mapping's
//! estimators ([`super::timebase`]).

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use aravis::glib::prelude::Cast as _;
use aravis::prelude::*;

use super::pixels::PixelFormat;
use super::timebase::{CameraToHost, HostToController, RESYNC_EXCHANGES};
use super::{Camera, CaptureError};
use crate::fit::FrameSpec;
use crate::frames::Frame;
use crate::stage::{Stage, StageError};

/// Buffers queued on the stream (frames the camera may deliver before the host reads).
pub const DEFAULT_BUFFERS: usize = 16;
/// Incomplete frames in a row that are dropped (and counted) before a capture fails.
pub const MAX_INCOMPLETE_IN_ROW: u32 = 3;
/// A stream is stalled when no frame came within this many frame periods...
const STALL_PERIODS: f64 = 5.0;
/// ...or within this long, whichever is longer.
const MIN_STALL: Duration = Duration::from_millis(500);
/// The trigger source by which the host triggers each frame itself (GenICam's name).
pub const SOFTWARE_TRIGGER: &str = "Software";

/// Without a frame rate (a triggered camera), how long a capture waits for a frame.
const TRIGGERED_WAIT: Duration = Duration::from_secs(5);
/// A frame rate read back this far from the one asked for was not reached.
const FRAME_RATE_TOLERANCE: f64 = 0.01;
/// Socket buffer asked for on a GigE Vision stream: without root (no raw packet socket)
/// the kernel's default drops most packets of a large frame (see FINDINGS.md).
const SOCKET_BUFFER_BYTES: i32 = 4_000_000;

/// Why a camera could not be found, opened or set up.
#[derive(Debug, thiserror::Error)]
pub enum GenicamError {
    /// No camera matched.
    #[error("{0}")]
    NotFound(String),
    /// `gige` without an id, and more than one camera found.
    #[error("more than one camera found ({0}); name one with --camera gige:ID (see `zfocus camera list`)")]
    Ambiguous(String),
    /// The camera does not offer this pixel format.
    #[error("the camera does not offer pixel format {asked}; it offers {offered}")]
    PixelFormatNotOffered {
        /// The format asked for.
        asked: String,
        /// What it offers.
        offered: String,
    },
    /// The camera offers no pixel format the host reads.
    #[error("the camera offers no monochrome format the host reads (Mono8, Mono10, Mono12, Mono12Packed, Mono12p, Mono16); it offers {offered}")]
    NoReadableFormat {
        /// What it offers.
        offered: String,
    },
    /// A setting outside the camera's range.
    #[error("{setting} {asked}: the camera takes {min}..={max}")]
    OutOfRange {
        /// The setting, as the flag names it.
        setting: &'static str,
        /// What was asked.
        asked: f64,
        /// The camera's least value.
        min: f64,
        /// The camera's greatest value.
        max: f64,
    },
    /// The camera accepted a frame rate but runs at another (exposure or bandwidth bound).
    #[error("--fps {asked}: the camera runs at {got:.3} frames/s with these settings (shorten the exposure, shrink the region or lower the rate)")]
    FrameRateNotReached {
        /// Asked for.
        asked: f64,
        /// Read back.
        got: f64,
    },
    /// A setting the camera cannot take (no such feature, or a value it refused).
    #[error("cannot set {setting}: {detail}")]
    Setting {
        /// The setting.
        setting: &'static str,
        /// The camera's (aravis's) message.
        detail: String,
    },
    /// Any other failure of the library or the camera.
    #[error("{what}: {detail}")]
    Aravis {
        /// What was being done.
        what: &'static str,
        /// aravis's message.
        detail: String,
    },
}

fn aravis_error(what: &'static str) -> impl FnOnce(aravis::glib::Error) -> GenicamError {
    move |e| GenicamError::Aravis {
        what,
        detail: e.message().to_owned(),
    }
}

fn setting_error(setting: &'static str) -> impl FnOnce(aravis::glib::Error) -> GenicamError {
    move |e| GenicamError::Setting {
        setting,
        detail: e.message().to_owned(),
    }
}

/// A camera the library found.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct DeviceEntry {
    /// The id to open it with (`--camera gige:ID`).
    pub id: String,
    /// Vendor.
    pub vendor: String,
    /// Model.
    pub model: String,
    /// The physical id (a GigE Vision camera's MAC address, a USB3 Vision camera's
    /// GUID).
    pub physical_id: String,
    /// Transport: "GigEVision", "USB3Vision", ...
    pub protocol: String,
    /// Network or bus address.
    pub address: String,
}

/// Every camera aravis finds now (GigE Vision discovery on every interface, USB3 Vision
/// on the bus), as the library lists them. About a second on a network.
pub fn list() -> Vec<DeviceEntry> {
    // aravis's device list is global state: one token for the process, behind a lock.
    static ARAVIS: OnceLock<Option<Mutex<aravis::Aravis>>> = OnceLock::new();
    let Some(token) = ARAVIS.get_or_init(|| aravis::Aravis::initialize().ok().map(Mutex::new))
    else {
        return Vec::new();
    };
    let devices = match token.lock() {
        Ok(t) => t.get_device_list(),
        Err(poisoned) => poisoned.into_inner().get_device_list(),
    };
    let s = |c: &std::ffi::CStr| c.to_string_lossy().into_owned();
    devices
        .iter()
        .map(|d| DeviceEntry {
            id: s(&d.id),
            vendor: s(&d.vendor),
            model: s(&d.model),
            physical_id: s(&d.physical_id),
            protocol: s(&d.protocol),
            address: s(&d.address),
        })
        .collect()
}

/// The id of the one camera `id` names: `None` means the only one found.
pub fn resolve(id: Option<&str>) -> Result<String, GenicamError> {
    let found = list();
    let names = || {
        found
            .iter()
            .map(|d| d.id.as_str())
            .collect::<Vec<_>>()
            .join(", ")
    };
    match id {
        Some(id) => match found
            .iter()
            .find(|d| d.id == id || d.physical_id == id || d.address == id)
        {
            Some(d) => Ok(d.id.clone()),
            None if found.is_empty() => Err(GenicamError::NotFound(format!(
                "no camera found, so none named {id:?}: check the cable, the network \
                 interface (GigE Vision discovery broadcasts on every interface) and, for \
                 USB3 Vision, the device's permissions (README \"Live cameras\")"
            ))),
            None => Err(GenicamError::NotFound(format!(
                "no camera {id:?}; found {}",
                names()
            ))),
        },
        None => match found.len() {
            0 => Err(GenicamError::NotFound(
                "no GenICam camera found (GigE Vision discovery on every interface, USB3 \
                 Vision on the bus): check the cable and the network interface, or run \
                 `zfocus-sim serve --camera gige` for the simulated one"
                    .into(),
            )),
            1 => Ok(found[0].id.clone()),
            _ => Err(GenicamError::Ambiguous(names())),
        },
    }
}

/// A sensor region, pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct Region {
    /// Left edge.
    pub x: u32,
    /// Top edge.
    pub y: u32,
    /// Width.
    pub width: u32,
    /// Height.
    pub height: u32,
}

/// How a loop wants the camera set up; `None` leaves the camera's own setting.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct GenicamSettings {
    /// Region of interest (after binning, in binned pixels, as GenICam defines it).
    pub region: Option<Region>,
    /// Binning, horizontal and vertical.
    pub binning: Option<(u32, u32)>,
    /// Pixel format; `None` keeps the camera's if the host reads it, else the deepest
    /// monochrome format it offers.
    pub pixel_format: Option<PixelFormat>,
    /// Exposure time, us.
    pub exposure_us: Option<f64>,
    /// Gain, in the camera's unit (dB on most).
    pub gain: Option<f64>,
    /// Frame rate, frames/s (free-running acquisition).
    pub frame_rate: Option<f64>,
    /// Hardware trigger source (e.g. "Line1"): the camera exposes on each edge.
    pub trigger: Option<String>,
    /// Stream buffers; 0 means [`DEFAULT_BUFFERS`].
    pub buffers: usize,
}

/// A camera as `zfocus camera info` describes it.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct CameraDescription {
    /// The id it was opened with.
    pub id: String,
    /// Vendor.
    pub vendor: String,
    /// Model.
    pub model: String,
    /// Serial number.
    pub serial: String,
    /// Transport.
    pub protocol: String,
    /// Full sensor size, pixels.
    pub sensor_px: [u32; 2],
    /// Present region.
    pub region: Region,
    /// Present binning.
    pub binning: [u32; 2],
    /// Every pixel format it offers.
    pub pixel_formats: Vec<String>,
    /// The present pixel format.
    pub pixel_format: String,
    /// Exposure time: present, least, greatest, us.
    pub exposure_us: Option<[f64; 3]>,
    /// Gain: present, least, greatest.
    pub gain: Option<[f64; 3]>,
    /// Frame rate: present, least, greatest, frames/s.
    pub frame_rate: Option<[f64; 3]>,
    /// Trigger sources it offers.
    pub trigger_sources: Vec<String>,
}

/// One frame as it came from the camera, with its clocks.
#[derive(Debug, Clone)]
pub struct Grabbed {
    /// The frame (index from 0 since acquisition began; time in s since then, host clock).
    pub frame: Frame,
    /// The camera's frame id.
    pub frame_id: u64,
    /// The camera's timestamp, ns of its own clock (0 if it gives none).
    pub camera_ns: u64,
    /// Arrival at the host, ns since the Unix epoch.
    pub arrival_ns: u64,
    /// The exposure on the host's clock, ns since the Unix epoch.
    pub exposure_ns: u64,
}

/// Counters of a stream.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
pub struct StreamCounters {
    /// Frames delivered complete.
    pub complete: u64,
    /// Frames dropped because they were incomplete.
    pub incomplete: u64,
    /// Gaps in the camera's frame ids (frames the host never received at all).
    pub missed: u64,
    /// Complete frames a loop passed over because they were exposed before it asked
    /// (while it was busy with the previous one).
    pub skipped: u64,
}

/// A GenICam camera, acquiring.
pub struct GenicamCamera {
    id: String,
    camera: aravis::Camera,
    stream: aravis::Stream,
    format: PixelFormat,
    width: u32,
    height: u32,
    wait: Duration,
    lost: Arc<AtomicBool>,
    to_host: CameraToHost,
    to_controller: Option<HostToController>,
    start_ns: u64,
    index: usize,
    last_frame_id: Option<u64>,
    counters: StreamCounters,
    acquiring: bool,
    /// Triggered by the host (`--trigger Software`): each grab sends the trigger, so
    /// each frame is exposed after the call that asks for it.
    software_trigger: bool,
}

impl std::fmt::Debug for GenicamCamera {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GenicamCamera")
            .field("id", &self.id)
            .field("format", &self.format)
            .field("size", &(self.width, self.height))
            .finish()
    }
}

/// Host time now, ns since the Unix epoch (the clock aravis stamps arrivals with).
pub fn host_now_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX))
}

impl GenicamCamera {
    /// Opens camera `id` (`None`: the only one found), applies `settings`, checking
    /// each against the camera's range first, and starts acquisition.
    pub fn open(
        id: Option<&str>,
        settings: &GenicamSettings,
    ) -> Result<GenicamCamera, GenicamError> {
        let id = resolve(id)?;
        let camera = aravis::Camera::new(Some(&id)).map_err(|e| {
            GenicamError::NotFound(format!("cannot open camera {id:?}: {}", e.message()))
        })?;
        apply(&camera, settings)?;
        let format = choose_format(&camera, settings.pixel_format)?;
        let (_, _, w, h) = camera
            .region()
            .map_err(aravis_error("reading the region"))?;
        let (width, height) = (u32::try_from(w).unwrap_or(0), u32::try_from(h).unwrap_or(0));
        let wait = match (&settings.trigger, camera.frame_rate().ok()) {
            (None, Some(fps)) if fps > 0.0 => {
                Duration::from_secs_f64(STALL_PERIODS / fps).max(MIN_STALL)
            }
            _ => TRIGGERED_WAIT,
        };
        let stream = camera
            .create_stream()
            .map_err(aravis_error("creating the stream"))?;
        if let Some(gv) = stream.downcast_ref::<aravis::GvStream>() {
            gv.set_socket_buffer(aravis::GvStreamSocketBuffer::Fixed);
            gv.set_socket_buffer_size(SOCKET_BUFFER_BYTES);
        }
        let payload = camera
            .payload()
            .map_err(aravis_error("reading the payload size"))?;
        let buffers = if settings.buffers == 0 {
            DEFAULT_BUFFERS
        } else {
            settings.buffers
        };
        for _ in 0..buffers {
            stream.push_buffer(aravis::Buffer::new_allocate(payload as usize));
        }
        let lost = Arc::new(AtomicBool::new(false));
        if let Some(device) = camera.device() {
            let flag = Arc::clone(&lost);
            device.connect_control_lost(move |_| flag.store(true, Ordering::Release));
        }
        camera
            .set_acquisition_mode(aravis::AcquisitionMode::Continuous)
            .map_err(setting_error("AcquisitionMode"))?;
        let start_ns = host_now_ns();
        camera
            .start_acquisition()
            .map_err(aravis_error("starting acquisition"))?;
        Ok(GenicamCamera {
            id,
            camera,
            stream,
            format,
            width,
            height,
            wait,
            lost,
            to_host: CameraToHost::default(),
            to_controller: None,
            start_ns,
            index: 0,
            last_frame_id: None,
            counters: StreamCounters::default(),
            acquiring: true,
            software_trigger: settings.trigger.as_deref() == Some(SOFTWARE_TRIGGER),
        })
    }

    /// What the camera is and offers.
    pub fn describe(&self) -> Result<CameraDescription, GenicamError> {
        describe(&self.id, &self.camera)
    }

    /// The pixel format frames arrive in.
    pub fn pixel_format(&self) -> PixelFormat {
        self.format
    }

    /// The stream's counters so far.
    pub fn counters(&self) -> StreamCounters {
        self.counters
    }

    /// Exchanges `exchanges` status requests with the controller behind `stage` to put
    /// the host's clock on the controller's; from then on [`Camera::controller_time_us`]
    /// gives each frame's exposure on the controller's clock. Returns the round trip of
    /// the best exchange, s (twice the mapping's largest error).
    pub fn sync_controller(
        &mut self,
        stage: &mut dyn Stage,
        exchanges: usize,
    ) -> Result<f64, StageError> {
        let map = self
            .to_controller
            .get_or_insert_with(HostToController::default);
        for _ in 0..exchanges.max(1) {
            let sent = host_now_ns();
            let status = stage.status()?;
            let received = host_now_ns();
            let controller_us = (status.controller_time_s * 1e6).round().max(0.0) as u64;
            map.observe(sent, controller_us, received);
        }
        Ok(map.uncertainty_ns().unwrap_or(0) as f64 * 1e-9)
    }

    /// The next complete frame, waiting at most the stall time (five frame periods, at
    /// least 0.5 s; 5 s for a triggered camera). Incomplete frames are dropped and
    /// counted, up to [`MAX_INCOMPLETE_IN_ROW`] in a row.
    pub fn grab(&mut self) -> Result<Grabbed, CaptureError> {
        let mut incomplete_in_row = 0u32;
        loop {
            if self.lost.load(Ordering::Acquire) {
                return Err(CaptureError::Lost {
                    camera: self.id.clone(),
                });
            }
            if self.software_trigger {
                self.camera
                    .software_trigger()
                    .map_err(|e| CaptureError::Trigger {
                        camera: self.id.clone(),
                        detail: e.message().to_owned(),
                    })?;
            }
            let wait_us = u64::try_from(self.wait.as_micros()).unwrap_or(u64::MAX);
            let Some(buffer) = self.stream.timeout_pop_buffer(wait_us) else {
                if self.lost.load(Ordering::Acquire) {
                    return Err(CaptureError::Lost {
                        camera: self.id.clone(),
                    });
                }
                return Err(CaptureError::Stalled {
                    camera: self.id.clone(),
                    waited_s: self.wait.as_secs_f64(),
                });
            };
            let arrival_ns = match buffer.system_timestamp() {
                0 => host_now_ns(),
                t => t,
            };
            let status = buffer.status();
            let frame_id = buffer.frame_id();
            if let Some(last) = self.last_frame_id {
                if frame_id > last + 1 {
                    self.counters.missed += frame_id - last - 1;
                }
            }
            self.last_frame_id = Some(frame_id);
            if status != aravis::BufferStatus::Success {
                self.stream.push_buffer(buffer);
                self.counters.incomplete += 1;
                incomplete_in_row += 1;
                if incomplete_in_row > MAX_INCOMPLETE_IN_ROW {
                    return Err(CaptureError::Incomplete {
                        camera: self.id.clone(),
                        frames: incomplete_in_row,
                        status: format!("{status:?}"),
                    });
                }
                continue;
            }
            let result = self.frame_from(&buffer, frame_id, arrival_ns);
            self.stream.push_buffer(buffer);
            let grabbed = result?;
            self.counters.complete += 1;
            self.index += 1;
            return Ok(grabbed);
        }
    }

    fn frame_from(
        &mut self,
        buffer: &aravis::Buffer,
        frame_id: u64,
        arrival_ns: u64,
    ) -> Result<Grabbed, CaptureError> {
        let width = u32::try_from(buffer.image_width()).unwrap_or(0);
        let height = u32::try_from(buffer.image_height()).unwrap_or(0);
        let code = buffer.image_pixel_format().raw();
        let format = PixelFormat::from_code(code).map_err(|e| CaptureError::Format {
            camera: self.id.clone(),
            detail: e.to_string(),
        })?;
        let data = buffer.image_data();
        let pixels = format
            .unpack(&data, width, height)
            .map_err(|e| CaptureError::Format {
                camera: self.id.clone(),
                detail: e.to_string(),
            })?;
        let camera_ns = buffer.timestamp();
        let exposure_ns = if camera_ns == 0 {
            arrival_ns
        } else {
            self.to_host.observe(camera_ns, arrival_ns)
        };
        let frame = Frame {
            index: self.index,
            timestamp_s: exposure_ns.saturating_sub(self.start_ns) as f64 * 1e-9,
            width_px: width,
            height_px: height,
            bit_depth: format.bit_depth().max(8),
            pixels,
            truth: None,
            notes: Vec::new(),
        };
        Ok(Grabbed {
            frame,
            frame_id,
            camera_ns,
            arrival_ns,
            exposure_ns,
        })
    }

    /// Stops acquisition (also done on drop).
    pub fn stop(&mut self) {
        if self.acquiring {
            let _ = self.camera.stop_acquisition();
            self.acquiring = false;
        }
    }
}

impl Drop for GenicamCamera {
    fn drop(&mut self) {
        self.stop();
    }
}

impl Camera for GenicamCamera {
    /// The first frame exposed after the call (as the loops need: a frame taken after
    /// the move they just made); frames the camera exposed before are skipped and
    /// counted ([`StreamCounters::skipped`]).
    fn capture(&mut self) -> Result<Frame, CaptureError> {
        let called = host_now_ns();
        loop {
            let g = self.grab()?;
            if g.exposure_ns >= called {
                return Ok(g.frame);
            }
            self.counters.skipped += 1;
        }
    }

    fn since_exposure(&self, frame: &Frame) -> Option<Duration> {
        let exposed = self.start_ns + (frame.timestamp_s * 1e9).round() as u64;
        Some(Duration::from_nanos(host_now_ns().saturating_sub(exposed)))
    }

    fn keep_in_sync(&mut self, stage: &mut dyn Stage) -> Result<usize, StageError> {
        match &self.to_controller {
            Some(map) if map.due(host_now_ns()) => {
                self.sync_controller(stage, RESYNC_EXCHANGES)?;
                Ok(RESYNC_EXCHANGES)
            }
            _ => Ok(0),
        }
    }

    fn controller_time_us(&self, frame: &Frame) -> Option<u64> {
        let host_ns = self.start_ns + (frame.timestamp_s * 1e9).round() as u64;
        self.to_controller.as_ref()?.to_controller_us(host_ns)
    }

    fn frame_spec(&self) -> Option<FrameSpec<'_>> {
        Some(FrameSpec {
            size_px: [self.width, self.height],
            scene: None,
        })
    }
}

/// The pixel format to acquire in: the one asked for if the camera offers it; else the
/// camera's present one if the host reads it; else the deepest monochrome one offered.
fn choose_format(
    camera: &aravis::Camera,
    asked: Option<PixelFormat>,
) -> Result<PixelFormat, GenicamError> {
    let offered: Vec<String> = camera
        .dup_available_pixel_formats_as_strings()
        .map_err(aravis_error("reading the pixel formats"))?
        .into_iter()
        .map(|s| s.to_string())
        .collect();
    let offered_list = || offered.join(", ");
    let chosen = match asked {
        Some(f) => {
            if !offered.iter().any(|o| o.eq_ignore_ascii_case(f.name())) {
                return Err(GenicamError::PixelFormatNotOffered {
                    asked: f.name().into(),
                    offered: offered_list(),
                });
            }
            f
        }
        None => {
            let present = camera
                .pixel_format_as_string()
                .ok()
                .and_then(|s| PixelFormat::from_name(&s));
            match present {
                Some(f) => return Ok(f),
                None => offered
                    .iter()
                    .filter_map(|o| PixelFormat::from_name(o))
                    .max_by_key(|f| f.bit_depth())
                    .ok_or_else(|| GenicamError::NoReadableFormat {
                        offered: offered_list(),
                    })?,
            }
        }
    };
    camera
        .set_pixel_format_from_string(chosen.name())
        .map_err(setting_error("PixelFormat"))?;
    Ok(chosen)
}

fn check_range(
    setting: &'static str,
    asked: f64,
    (min, max): (f64, f64),
) -> Result<(), GenicamError> {
    if asked.is_finite() && asked >= min && asked <= max {
        Ok(())
    } else {
        Err(GenicamError::OutOfRange {
            setting,
            asked,
            min,
            max,
        })
    }
}

/// Applies `s` to `camera`, each value checked against the camera's bounds first.
fn apply(camera: &aravis::Camera, s: &GenicamSettings) -> Result<(), GenicamError> {
    if let Some((bx, by)) = s.binning {
        let xb = camera
            .x_binning_bounds()
            .map_err(setting_error("binning"))?;
        let yb = camera
            .y_binning_bounds()
            .map_err(setting_error("binning"))?;
        check_range(
            "--binning (x)",
            f64::from(bx),
            (f64::from(xb.0), f64::from(xb.1)),
        )?;
        check_range(
            "--binning (y)",
            f64::from(by),
            (f64::from(yb.0), f64::from(yb.1)),
        )?;
        camera
            .set_binning(bx as i32, by as i32)
            .map_err(setting_error("binning"))?;
    }
    if let Some(r) = s.region {
        let wb = camera.width_bounds().map_err(setting_error("--roi"))?;
        let hb = camera.height_bounds().map_err(setting_error("--roi"))?;
        check_range(
            "--roi width",
            f64::from(r.width),
            (f64::from(wb.0), f64::from(wb.1)),
        )?;
        check_range(
            "--roi height",
            f64::from(r.height),
            (f64::from(hb.0), f64::from(hb.1)),
        )?;
        let (sw, sh) = camera.sensor_size().map_err(setting_error("--roi"))?;
        let (sw, sh) = (
            u64::try_from(sw).unwrap_or(0),
            u64::try_from(sh).unwrap_or(0),
        );
        let (bx, by) = s.binning.unwrap_or((1, 1));
        if u64::from(r.x) + u64::from(r.width) > sw / u64::from(bx.max(1))
            || u64::from(r.y) + u64::from(r.height) > sh / u64::from(by.max(1))
        {
            return Err(GenicamError::Setting {
                setting: "--roi",
                detail: format!(
                    "{}x{} at ({}, {}) does not fit the {}x{} sensor (binned {}x{})",
                    r.width, r.height, r.x, r.y, sw, sh, bx, by
                ),
            });
        }
        camera
            .set_region(r.x as i32, r.y as i32, r.width as i32, r.height as i32)
            .map_err(setting_error("--roi"))?;
    }
    if let Some(us) = s.exposure_us {
        let b = camera
            .exposure_time_bounds()
            .map_err(setting_error("--exposure-us"))?;
        check_range("--exposure-us", us, b)?;
        camera
            .set_exposure_time(us)
            .map_err(setting_error("--exposure-us"))?;
    }
    if let Some(g) = s.gain {
        let b = camera.gain_bounds().map_err(setting_error("--gain"))?;
        check_range("--gain", g, b)?;
        camera.set_gain(g).map_err(setting_error("--gain"))?;
    }
    match &s.trigger {
        Some(source) => {
            let sources: Vec<String> = camera
                .dup_available_trigger_sources()
                .map_err(setting_error("--trigger"))?
                .into_iter()
                .map(|s| s.to_string())
                .collect();
            if !sources.iter().any(|x| x == source) {
                return Err(GenicamError::Setting {
                    setting: "--trigger",
                    detail: format!(
                        "the camera has no trigger source {source:?}; it offers {}",
                        if sources.is_empty() {
                            "none".to_owned()
                        } else {
                            sources.join(", ")
                        }
                    ),
                });
            }
            camera
                .set_trigger(source)
                .map_err(setting_error("--trigger"))?;
        }
        None => {
            if let Some(fps) = s.frame_rate {
                let b = camera.frame_rate_bounds().map_err(setting_error("--fps"))?;
                check_range("--fps", fps, b)?;
                camera.set_frame_rate(fps).map_err(setting_error("--fps"))?;
                let got = camera.frame_rate().map_err(setting_error("--fps"))?;
                if (got - fps).abs() > FRAME_RATE_TOLERANCE * fps {
                    return Err(GenicamError::FrameRateNotReached { asked: fps, got });
                }
            }
        }
    }
    Ok(())
}

fn describe(id: &str, camera: &aravis::Camera) -> Result<CameraDescription, GenicamError> {
    let text = |r: Result<aravis::glib::GString, aravis::glib::Error>| {
        r.map(|s| s.to_string()).unwrap_or_default()
    };
    let (sw, sh) = camera
        .sensor_size()
        .map_err(aravis_error("reading the sensor size"))?;
    let (x, y, w, h) = camera
        .region()
        .map_err(aravis_error("reading the region"))?;
    let (bx, by) = camera.binning().unwrap_or((1, 1));
    let u = |v: i32| u32::try_from(v).unwrap_or(0);
    let bounded = |present: Result<f64, aravis::glib::Error>,
                   bounds: Result<(f64, f64), aravis::glib::Error>| {
        match (present, bounds) {
            (Ok(p), Ok((lo, hi))) => Some([p, lo, hi]),
            _ => None,
        }
    };
    Ok(CameraDescription {
        id: id.to_owned(),
        vendor: text(camera.vendor_name()),
        model: text(camera.model_name()),
        serial: text(camera.device_serial_number()),
        protocol: if camera.is_gv_device() {
            "GigEVision".into()
        } else if camera.is_uv_device() {
            "USB3Vision".into()
        } else {
            String::new()
        },
        sensor_px: [u(sw), u(sh)],
        region: Region {
            x: u(x),
            y: u(y),
            width: u(w),
            height: u(h),
        },
        binning: [u(bx), u(by)],
        pixel_formats: camera
            .dup_available_pixel_formats_as_strings()
            .map(|v| v.into_iter().map(|s| s.to_string()).collect())
            .unwrap_or_default(),
        pixel_format: text(camera.pixel_format_as_string()),
        exposure_us: bounded(camera.exposure_time(), camera.exposure_time_bounds()),
        gain: bounded(camera.gain(), camera.gain_bounds()),
        frame_rate: bounded(camera.frame_rate(), camera.frame_rate_bounds()),
        trigger_sources: camera
            .dup_available_trigger_sources()
            .map(|v| v.into_iter().map(|s| s.to_string()).collect())
            .unwrap_or_default(),
    })
}

/// Opens camera `id` without starting acquisition and describes it (`camera info`).
pub fn info(id: Option<&str>) -> Result<CameraDescription, GenicamError> {
    let id = resolve(id)?;
    let camera = aravis::Camera::new(Some(&id)).map_err(|e| {
        GenicamError::NotFound(format!("cannot open camera {id:?}: {}", e.message()))
    })?;
    describe(&id, &camera)
}
