//! The rig's camera as a GigE Vision camera on the network (`zfocus-sim serve --camera
//! gige`), behind the `genicam` feature.
//!
//! Owns: aravis's fake GigE Vision camera (`ArvGvFakeCamera`, the GenICam device aravis
//! ships for testing clients) on an interface of this machine, its sensor sized to the
//! scene's frame, and its fill hook: each frame is rendered by the rig's optics
//! ([`SceneRenderer`]) at the true position of the axis that carries the object *at the
//! moment the frame is taken*, plus the object's own motion, with the exposure time,
//! gain and pixel format the client set. A host then reaches the rig through exactly
//! the interfaces of a real one: a serial port and a GigE Vision stream.
//!
//! The one `unsafe` part of the crate: the fill hook is a C callback. Its data is a
//! `Box` this module owns; the hook is removed before the box is freed, and the hook
//! never unwinds into C (a panic is caught and counted).

#![allow(unsafe_code)]

use std::ffi::c_void;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant as WallInstant;

use aravis::glib::translate::ToGlibPtr;

use crate::camera::{
    frame_seed, BitDepth, CameraError, Microscope, RawImage, Scene, SceneRenderer, Trajectory,
};
use crate::rig::RigClock;

/// PFNC code of Mono16 (the fake camera offers it and Mono8, taken for anything else).
const MONO16: u32 = 0x0110_0007;

/// Piezo position at which an object on the piezo is in focus, um (mid-travel).
pub const PIEZO_FOCUS_UM: f64 = 50.0;
/// Manipulator position at which the pipette's tip is in focus, um (the park position).
pub const MANIPULATOR_FOCUS_UM: f64 = 12_500.0;

/// How the served camera is set up.
#[derive(Debug, Clone)]
pub struct GigeConfig {
    /// What the camera looks at.
    pub scene: Scene,
    /// The object's own motion relative to the axis that carries it (time 0 is when
    /// the camera starts serving).
    pub object: Trajectory,
    /// Seed of the sensor noise (frame `i` uses `frame_seed(seed, i)`).
    pub seed: u64,
    /// The interface to serve on (an address of this machine, e.g. 127.0.0.1).
    pub interface: String,
    /// The camera's serial number (its GigE Vision id is "Aravis-Fake-" + it).
    pub serial: String,
    /// A sensor larger than the scene's frame, width x height px (`None`: the scene's
    /// frame): the rendered frame is repeated across it, for throughput measurements at
    /// a real camera's sizes (the optics is still rendered once per frame).
    pub sensor_px: Option<(u32, u32)>,
}

/// Why the served camera could not start.
#[derive(Debug, thiserror::Error)]
pub enum GigeError {
    /// The scene's renderer could not be built.
    #[error("the simulated camera: {0}")]
    Camera(#[from] CameraError),
    /// aravis's fake camera did not start on the interface.
    #[error("cannot serve a GigE Vision camera on {interface}: {why}")]
    Serve {
        /// The interface asked for.
        interface: String,
        /// Why.
        why: String,
    },
}

/// The largest sensor side served, px.
pub const MAX_SENSOR_PX: u32 = 8192;

/// The GigE Vision control protocol's UDP port (GVCP), which the device holds.
pub const GVCP_PORT: u16 = 3956;

/// What the served camera did so far.
#[derive(Debug, Default)]
pub struct GigeCounters {
    frames: AtomicU64,
    failed: AtomicU64,
    render_us_total: AtomicU64,
}

impl GigeCounters {
    /// Frames rendered and handed to the stream.
    pub fn frames(&self) -> u64 {
        self.frames.load(Ordering::Relaxed)
    }

    /// Frames that could not be rendered (sent black; the rig stopped, or a defocus out
    /// of the renderer's range).
    pub fn failed(&self) -> u64 {
        self.failed.load(Ordering::Relaxed)
    }

    /// Mean render time per frame, s.
    pub fn mean_render_s(&self) -> f64 {
        let n = self.frames().max(1);
        self.render_us_total.load(Ordering::Relaxed) as f64 * 1e-6 / n as f64
    }
}

/// Which axis carries the object, and where it is in focus.
#[derive(Debug, Clone, Copy)]
enum Carrier {
    /// On the piezo, which rides on the manipulator's z (the simulated rig's coarse/fine
    /// focus drive, issue 20): the manipulator's travel since `manipulator_ref_nm` moves
    /// the object too.
    Piezo {
        manipulator_ref_nm: f64,
    },
    Manipulator,
}

/// The fill hook's state.
struct Fill {
    renderer: SceneRenderer,
    /// The exposure time and gain the preset's sensor stands for (the fake camera's
    /// values at start), and the sensor as last set.
    nominal: (u32, u32),
    sensor: (u32, u32, u32),
    clock: RigClock,
    carrier: Carrier,
    object: Trajectory,
    seed: u64,
    start: WallInstant,
    frame: RawImage,
    counters: Arc<GigeCounters>,
}

/// The fake camera's gain register is an integer; each step is 0.1 dB here (0 = the
/// preset's gain).
const GAIN_STEP_DB: f64 = 0.1;

impl Fill {
    /// Renders one frame into `out` (`width x height` at `offset`, in `pixel_format`).
    fn fill(
        &mut self,
        out: &mut [u8],
        region: [u32; 4],
        exposure_us: u32,
        gain: u32,
        pixel_format: u32,
    ) -> Result<(), String> {
        let bits = if pixel_format == MONO16 {
            BitDepth::Sixteen
        } else {
            BitDepth::Eight
        };
        let key = (exposure_us, gain, bits.bits().into());
        if key != self.sensor {
            let scale = f64::from(exposure_us.max(1)) / f64::from(self.nominal.0.max(1));
            let gain_db = (f64::from(gain) - f64::from(self.nominal.1)) * GAIN_STEP_DB;
            self.renderer
                .set_sensor(scale, 10f64.powf(gain_db / 20.0), bits)
                .map_err(|e| e.to_string())?;
            self.sensor = key;
        }
        let truth = self.clock.truth().map_err(|e| e.to_string())?;
        let t_s = self.start.elapsed().as_secs_f64();
        let (axis_um, focus_um) = match self.carrier {
            Carrier::Piezo { manipulator_ref_nm } => (
                (truth.piezo_nm + (truth.manipulator_nm - manipulator_ref_nm)) / 1000.0,
                PIEZO_FOCUS_UM,
            ),
            Carrier::Manipulator => (truth.manipulator_nm / 1000.0, MANIPULATOR_FOCUS_UM),
        };
        let defocus_um = axis_um + self.object.z_um(t_s) - focus_um;
        let index = self.counters.frames.load(Ordering::Relaxed);
        self.renderer
            .render_into(
                defocus_um,
                None,
                frame_seed(self.seed, index),
                &mut self.frame,
            )
            .map_err(|e| e.to_string())?;
        let [x0, y0, w, h] = region;
        let fw = self.frame.width as usize;
        let fh = self.frame.height as usize;
        if fw == 0 || fh == 0 || self.frame.pixels.len() < fw * fh {
            return Err("the renderer gave an empty frame".into());
        }
        let bpp = if bits == BitDepth::Sixteen { 2 } else { 1 };
        for y in 0..h as usize {
            for x in 0..w as usize {
                let (sx, sy) = (x + x0 as usize, y + y0 as usize);
                // A sensor larger than the scene's frame repeats it.
                let v = self.frame.pixels[(sy % fh) * fw + sx % fw];
                let i = (y * w as usize + x) * bpp;
                if bpp == 2 {
                    if let Some(d) = out.get_mut(i..i + 2) {
                        d.copy_from_slice(&v.to_le_bytes());
                    }
                } else if let Some(d) = out.get_mut(i) {
                    *d = v.min(255) as u8;
                }
            }
        }
        Ok(())
    }
}

/// The fill hook aravis calls on its camera thread for every frame.
unsafe extern "C" fn fill_hook(
    buffer: *mut aravis_sys::ArvBuffer,
    data: *mut c_void,
    exposure_us: u32,
    gain: u32,
    pixel_format: aravis_sys::ArvPixelFormat,
) {
    if buffer.is_null() || data.is_null() {
        return;
    }
    // SAFETY: `data` is the `Mutex<Fill>` that `GigeServer` boxed and keeps alive until
    // it has removed this hook (see `Drop`); aravis calls the hook on one thread at a
    // time, under its own lock, and the Mutex guards the state besides.
    let fill = unsafe { &*(data as *const Mutex<Fill>) };
    // SAFETY: `buffer` is the live buffer aravis is filling; its image size is set
    // before the hook runs (the buffer's own size field may be stale there, so the
    // length is computed from width x height x bytes per pixel, and capped by it).
    let (out, region) = unsafe {
        let w = aravis_sys::arv_buffer_get_image_width(buffer).max(0) as u32;
        let h = aravis_sys::arv_buffer_get_image_height(buffer).max(0) as u32;
        let x = aravis_sys::arv_buffer_get_image_x(buffer).max(0) as u32;
        let y = aravis_sys::arv_buffer_get_image_y(buffer).max(0) as u32;
        let mut size: usize = 0;
        let ptr = aravis_sys::arv_buffer_get_data(buffer, &mut size);
        let bpp = if pixel_format == MONO16 { 2 } else { 1 };
        // aravis checked before calling the hook that the buffer holds the payload.
        let len = w as usize * h as usize * bpp;
        if ptr.is_null() {
            return;
        }
        (std::slice::from_raw_parts_mut(ptr, len), [x, y, w, h])
    };
    let result = catch_unwind(AssertUnwindSafe(|| {
        let Ok(mut f) = fill.lock() else {
            return Err("the camera's state was poisoned".to_owned());
        };
        let started = WallInstant::now();
        let r = f.fill(out, region, exposure_us, gain, pixel_format);
        let us = u64::try_from(started.elapsed().as_micros()).unwrap_or(u64::MAX);
        f.counters.render_us_total.fetch_add(us, Ordering::Relaxed);
        f.counters.frames.fetch_add(1, Ordering::Relaxed);
        r
    }));
    if !matches!(result, Ok(Ok(()))) {
        out.fill(0);
        if let Ok(f) = fill.lock() {
            f.counters.failed.fetch_add(1, Ordering::Relaxed);
        }
    }
}

/// The rig's camera, served as a GigE Vision camera while this lives.
pub struct GigeServer {
    fake: aravis::GvFakeCamera,
    fill: *mut Mutex<Fill>,
    counters: Arc<GigeCounters>,
    id: String,
    size: (u32, u32),
    started: WallInstant,
}

impl std::fmt::Debug for GigeServer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GigeServer").field("id", &self.id).finish()
    }
}

impl GigeServer {
    /// Starts serving the camera of `config` on the rig whose clock is `clock`.
    ///
    /// Refused when another GigE Vision device already holds the control port (3956) on
    /// that address: aravis would start a second one beside it, and a client's requests
    /// would reach either (a client once focused on the other rig's frames).
    pub fn start(clock: RigClock, config: GigeConfig) -> Result<GigeServer, GigeError> {
        config.object.validate()?;
        let c = config.scene.camera_config();
        let (fw, fh) = (c.width_px as u32, c.height_px as u32);
        let (w, h) = match config.sensor_px {
            Some((w, h)) if w >= fw && h >= fh && w <= MAX_SENSOR_PX && h <= MAX_SENSOR_PX => {
                (w, h)
            }
            Some((w, h)) => {
                return Err(GigeError::Serve {
                    interface: config.interface.clone(),
                    why: format!(
                        "a {w}x{h} sensor: it must be at least the scene's {fw}x{fh} frame and at most {MAX_SENSOR_PX} px a side"
                    ),
                })
            }
            None => (fw, fh),
        };
        if let Ok(ip) = config.interface.parse::<std::net::IpAddr>() {
            if let Err(e) = std::net::UdpSocket::bind((ip, GVCP_PORT)) {
                return Err(GigeError::Serve {
                    interface: config.interface.clone(),
                    why: if e.kind() == std::io::ErrorKind::AddrInUse {
                        format!(
                            "another GigE Vision device already serves on {ip}:{GVCP_PORT} \
                             (another zfocus-sim serve --camera gige?); stop it first"
                        )
                    } else {
                        format!("cannot bind {ip}:{GVCP_PORT}: {e}")
                    },
                });
            }
        }
        let carrier = match config.scene {
            Scene::Pipette(_) => Carrier::Manipulator,
            _ => Carrier::Piezo {
                manipulator_ref_nm: clock
                    .truth()
                    .map_err(|e| GigeError::Serve {
                        interface: config.interface.clone(),
                        why: format!("cannot read the rig: {e}"),
                    })?
                    .manipulator_nm,
            },
        };
        let microscope = Microscope::new(config.scene.camera_config())?;
        let renderer = SceneRenderer::new(config.scene.clone(), &microscope)?;
        let fake = aravis::GvFakeCamera::new(Some(&config.interface), Some(&config.serial));
        if !fake.is_running() {
            return Err(GigeError::Serve {
                interface: config.interface.clone(),
                why: "aravis's fake camera did not start (is the address one of this \
                      machine's, and UDP port 3956 free?)"
                    .into(),
            });
        }
        let Some(camera) = fake.fake_camera() else {
            return Err(GigeError::Serve {
                interface: config.interface.clone(),
                why: "no fake camera behind the GigE Vision device".into(),
            });
        };
        // The sensor is the scene's frame; the client may take a region of it.
        use aravis_sys::{
            ARV_FAKE_CAMERA_REGISTER_EXPOSURE_TIME_US as EXPOSURE,
            ARV_FAKE_CAMERA_REGISTER_GAIN_RAW as GAIN, ARV_FAKE_CAMERA_REGISTER_HEIGHT as HEIGHT,
            ARV_FAKE_CAMERA_REGISTER_SENSOR_HEIGHT as SENSOR_HEIGHT,
            ARV_FAKE_CAMERA_REGISTER_SENSOR_WIDTH as SENSOR_WIDTH,
            ARV_FAKE_CAMERA_REGISTER_WIDTH as WIDTH,
        };
        for (reg, v) in [
            (SENSOR_WIDTH, w),
            (SENSOR_HEIGHT, h),
            (WIDTH, w),
            (HEIGHT, h),
        ] {
            camera.write_register(reg as u32, v);
        }
        camera.write_register(GAIN as u32, 0);
        // Software triggers (`--trigger Software`) are looked for once per 1/this s: 1 ms
        // (aravis's default, 25 Hz, would add up to 40 ms to each triggered frame).
        camera.set_trigger_frequency(1000.0);
        let exposure = camera.read_register(EXPOSURE as u32).unwrap_or(1000);
        let counters = Arc::new(GigeCounters::default());
        let started = WallInstant::now();
        let fill = Box::into_raw(Box::new(Mutex::new(Fill {
            renderer,
            nominal: (exposure, 0),
            sensor: (0, 0, 0),
            clock,
            carrier,
            object: config.object,
            seed: config.seed,
            start: started,
            frame: RawImage {
                width: 0,
                height: 0,
                bit_depth: 0,
                pixels: Vec::new(),
            },
            counters: Arc::clone(&counters),
        })));
        // SAFETY: `camera` is a live ArvFakeCamera; `fill` stays valid until `Drop`
        // removes the hook again.
        unsafe {
            aravis_sys::arv_fake_camera_set_fill_pattern(
                camera.to_glib_none().0,
                Some(fill_hook),
                fill.cast::<c_void>(),
            );
        }
        Ok(GigeServer {
            fake,
            fill,
            counters,
            id: format!("Aravis-Fake-{}", config.serial),
            size: (w, h),
            started,
        })
    }

    /// The GigE Vision id a client opens it by (`--camera gige:ID`).
    pub fn id(&self) -> &str {
        &self.id
    }

    /// The sensor's size, pixels.
    pub fn size_px(&self) -> (u32, u32) {
        self.size
    }

    /// What it served so far.
    pub fn counters(&self) -> &GigeCounters {
        &self.counters
    }

    /// The wall-clock instant the object's motion started from (its time 0).
    pub fn started(&self) -> WallInstant {
        self.started
    }

    /// Makes the stream lose this fraction of its packets, in 0..=1 (a congested or
    /// faulty network; the fake camera does not answer resend requests, so a frame
    /// that lost a packet arrives incomplete).
    pub fn set_packet_loss(&self, ratio: f64) {
        self.fake.set_gvsp_lost_ratio(ratio.clamp(0.0, 1.0));
    }
}

impl Drop for GigeServer {
    fn drop(&mut self) {
        let Some(camera) = self.fake.fake_camera() else {
            // The hook cannot be removed, so its state must outlive the camera: leaked.
            return;
        };
        // SAFETY: the hook is replaced under aravis's fill lock (which a running hook
        // holds), so once this returns aravis never reads `fill` again.
        unsafe {
            aravis_sys::arv_fake_camera_set_fill_pattern(
                camera.to_glib_none().0,
                None,
                std::ptr::null_mut(),
            );
        }
        // SAFETY: `fill` came from `Box::into_raw` in `start` and is freed only here.
        drop(unsafe { Box::from_raw(self.fill) });
    }
}
