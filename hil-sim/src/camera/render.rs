//! Rendering frames of one scene: per-pose precomputation and the per-frame pipeline.
//!
//! Owns the order of the optical steps; the steps themselves live in `slicing`,
//! `propagation`, `microscope` and `sensor`.
//!
//! Per pose (precomputation), for every source point `s` of the Köhler model: a tilted
//! unit plane wave enters the body from the top (far from the objective: the light goes
//! towards `-z`), passes each non-empty slab's screen, and is propagated between
//! screens by the angular spectrum (multi-slice). The exit field at the lowest screen
//! plane `z_e` is Fourier transformed, cut by the pupil and stored as
//! `S_s(f) = U_s(f) exp(i kz(f) z_e)` over the pupil only.
//!
//! Per frame at defocus `d`: the focal plane sits at body-local `z = -d`, a distance
//! `z_e + d` along the light from the exit plane, so the field in focus is
//! `E_s = IFFT(S_s(f) exp(i kz(f) d))`: forward propagation for `d > 0` (the object
//! beyond the focal plane), back-propagation in the medium for `d < 0` (the virtual
//! field that an ideal objective focused inside or above the object images). The
//! noise-free image is `I = sum_s w_s |E_s|^2` (1 = unobstructed background), then the
//! sensor adds vignetting, shot and read noise and quantises. Only the pupil bins are
//! touched before the inverse FFT, whose zero rows are skipped, and `|E_s|^2` is summed
//! column block by column block as the FFT finishes them. At 100x the fields are
//! computed on a 160 x 160 grid, which holds their intensity without aliasing, and the
//! sum is Fourier-interpolated to the 256 x 256 frame once (see `microscope`).
//!
//! Two worker threads split the source points by index parity, each into its own sum,
//! and the two sums are added in a fixed order: frames do not depend on the thread count
//! or on scheduling, only on the inputs and the seed (on one build and CPU: `rustfft`
//! picks its SIMD code at run time).

use std::time::{Duration, Instant};

use rustfft::num_complex::Complex32;

use super::config::BitDepth;
use super::error::CameraError;
use super::fft2::transpose;
use super::microscope::{Microscope, Optics};
use super::propagation::{propagate, PropagationScratch};
use super::scene::{Pose, Scene};
use super::sensor::{RawImage, Sensor};
use super::slicing::{Screen, Slicer};

/// Largest |defocus| the renderer accepts, um.
pub const MAX_DEFOCUS_UM: f64 = 10_000.0;

/// Renders frames of one scene through one camera.
///
/// Building one precomputes the scene's spectra (seconds for the 800 x 800 pipette
/// field); a clone copies them, so a test suite that needs many cameras on one scene
/// builds it once and clones it.
#[derive(Clone)]
pub struct SceneRenderer {
    scene: Scene,
    camera: Microscope,
    sensor: Sensor,
    /// The pose the spectra are for (`None` for scenes without a pose).
    pose: Option<Pose>,
    /// Per source point, the exit spectrum times the pupil, over the pupil support.
    spectra: Vec<Vec<Complex32>>,
    /// Per distinct `|f|` in the pupil, `exp(i kz d)` of the current frame.
    key_cis: Vec<Complex32>,
    /// The same per pupil bin (in `Optics::support` order), shared by all sources.
    bin_cis: Vec<Complex32>,
    workers: [Worker; 2],
    /// Fourier interpolation buffers (field grid spectrum, frame spectrum, frame field).
    up_in: Vec<Complex32>,
    up_spec: Vec<Complex32>,
    up_out: Vec<Complex32>,
    up_re: Vec<f32>,
    intensity: Vec<f32>,
    /// Where the scene appears shifted to in the frame, pixels (see
    /// [`SceneRenderer::set_shift_px`]).
    shift_px: [i64; 2],
    precompute: Duration,
}

/// One thread's buffers; worker `g` renders the source points with index `i % 2 == g`,
/// whatever the number of threads, so the sums (and frames) never depend on it.
#[derive(Clone)]
struct Worker {
    spectrum: Vec<Complex32>,
    block: Vec<Complex32>,
    field: Vec<Complex32>,
    scratch: PropagationScratch,
    acc: Vec<f32>,
}

impl std::fmt::Debug for SceneRenderer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SceneRenderer")
            .field("scene", &self.scene.name())
            .field("pose", &self.pose)
            .field("precompute", &self.precompute)
            .finish()
    }
}

impl SceneRenderer {
    /// Builds the renderer and precomputes the scene at its default pose ([`Pose::FLAT`]
    /// for scenes with a pose).
    pub fn new(scene: Scene, camera: &Microscope) -> Result<Self, CameraError> {
        let o = &camera.optics;
        let n = o.grid.width * o.grid.height;
        let nf = o.field.width * o.field.height;
        let frame_n = o.frame.width * o.frame.height;
        // Without interpolation the workers sum the frame window only.
        let acc_n = if o.field.upsample.is_some() {
            nf
        } else {
            frame_n
        };
        let worker = || {
            let mut scratch = PropagationScratch::new(&o.fft, n);
            let len = scratch.fft.len().max(o.field.fft.scratch_len());
            scratch.fft.resize(len, Complex32::default());
            Worker {
                spectrum: vec![Complex32::default(); nf],
                block: vec![Complex32::default(); o.field.fft.block_len()],
                field: vec![Complex32::default(); nf],
                scratch,
                acc: vec![0.0; acc_n],
            }
        };
        let up = if o.field.upsample.is_some() { n } else { 0 };
        let pose = scene.takes_pose().then_some(Pose::FLAT);
        let mut r = Self {
            sensor: Sensor::new(&camera.config),
            camera: camera.clone(),
            pose,
            spectra: Vec::new(),
            key_cis: vec![Complex32::default(); o.key_kz.len()],
            bin_cis: vec![Complex32::default(); o.support.len()],
            workers: [worker(), worker()],
            up_in: vec![Complex32::default(); if up > 0 { nf } else { 0 }],
            up_spec: vec![Complex32::default(); up],
            up_out: vec![Complex32::default(); up],
            up_re: vec![0.0; up],
            intensity: vec![0.0; frame_n],
            shift_px: [0, 0],
            precompute: Duration::ZERO,
            scene,
        };
        r.precompute(pose)?;
        Ok(r)
    }

    /// Sets the sensor as a live camera's client left it: the exposure scaled by
    /// `exposure_scale` from the preset's, the gain by `gain` (a factor, 1 = the
    /// preset's), read out at `bit_depth`. The optics are unchanged; frames rendered
    /// after it use the new sensor. Both factors must be finite and above 0.
    pub fn set_sensor(
        &mut self,
        exposure_scale: f64,
        gain: f64,
        bit_depth: BitDepth,
    ) -> Result<(), CameraError> {
        for (name, value) in [("exposure_scale", exposure_scale), ("gain", gain)] {
            if !(value.is_finite() && value > 0.0) {
                return Err(CameraError::InvalidParameter {
                    name,
                    value,
                    expected: "finite and above 0",
                });
            }
        }
        self.sensor = Sensor::adjusted(&self.camera.config, exposure_scale, gain, bit_depth);
        Ok(())
    }

    /// The scene.
    pub fn scene(&self) -> &Scene {
        &self.scene
    }

    /// The camera.
    pub fn camera(&self) -> &Microscope {
        &self.camera
    }

    /// The pose of the last precomputation.
    pub fn pose(&self) -> Option<Pose> {
        self.pose
    }

    /// Wall time of the last precomputation (multi-slice through the object).
    pub fn precompute_time(&self) -> Duration {
        self.precompute
    }

    /// Shifts the scene by whole pixels in the frame (`+x` right, `+y` down) for the
    /// frames that follow, without a new precomputation: the frame's window moves within
    /// the simulated field, into the guard band ([`crate::camera::CameraConfig::guard_px`]),
    /// which shrinks on the side it moves to by as much. At most the guard band either
    /// way; `[0, 0]` (the default) is the centred frame.
    pub fn set_shift_px(&mut self, shift_px: [i64; 2]) -> Result<(), CameraError> {
        let o = &self.camera.optics;
        for (s, name, x0, side, grid) in [
            (
                shift_px[0],
                "shift_px.x",
                o.frame.x0,
                o.frame.width,
                o.grid.width,
            ),
            (
                shift_px[1],
                "shift_px.y",
                o.frame.y0,
                o.frame.height,
                o.grid.height,
            ),
        ] {
            let origin = x0 as i64 - s;
            if origin < 0 || origin + side as i64 > grid as i64 {
                return Err(CameraError::InvalidParameter {
                    name,
                    value: s as f64,
                    expected: "within the camera's guard band (camera.guard_px)",
                });
            }
        }
        self.shift_px = shift_px;
        Ok(())
    }

    /// The current shift, pixels.
    pub fn shift_px(&self) -> [i64; 2] {
        self.shift_px
    }

    /// A camera frame at `defocus_um` (the reference plane's defocus: object z minus
    /// focal-plane z) and `pose`, with noise drawn from `seed`. The same inputs and seed
    /// give the same bytes. A new pose triggers a new precomputation.
    pub fn render(
        &mut self,
        defocus_um: f64,
        pose: Option<Pose>,
        seed: u64,
    ) -> Result<RawImage, CameraError> {
        let mut frame = RawImage {
            width: 0,
            height: 0,
            bit_depth: 0,
            pixels: Vec::new(),
        };
        self.render_into(defocus_um, pose, seed, &mut frame)?;
        Ok(frame)
    }

    /// [`Self::render`] into an existing frame, reusing its pixel buffer.
    pub fn render_into(
        &mut self,
        defocus_um: f64,
        pose: Option<Pose>,
        seed: u64,
        frame: &mut RawImage,
    ) -> Result<(), CameraError> {
        self.intensity(defocus_um, pose)?;
        let fw = &self.camera.optics.frame;
        self.sensor.expose(
            &self.intensity,
            &self.camera.optics.vignette,
            fw.width,
            fw.height,
            seed,
            frame,
        );
        Ok(())
    }

    /// The noise-free image intensity (row-major, 1 = unobstructed background, before
    /// vignetting) at `defocus_um` and `pose`.
    pub fn intensity(
        &mut self,
        defocus_um: f64,
        pose: Option<Pose>,
    ) -> Result<&[f32], CameraError> {
        if !(defocus_um.is_finite() && defocus_um.abs() <= MAX_DEFOCUS_UM) {
            return Err(CameraError::InvalidParameter {
                name: "defocus_um",
                value: defocus_um,
                expected: "finite, |defocus| <= 10000 um",
            });
        }
        let pose = match pose {
            Some(_) if !self.scene.takes_pose() => {
                return Err(CameraError::PoseNotSupported {
                    scene: self.scene.name(),
                });
            }
            Some(p) => Some(p),
            None => self.scene.takes_pose().then_some(Pose::FLAT),
        };
        if pose != self.pose {
            self.precompute(pose)?;
        }
        self.image(defocus_um);
        Ok(&self.intensity)
    }

    fn image(&mut self, defocus_um: f64) {
        let o: &Optics = &self.camera.optics;
        for (c, &kz) in self.key_cis.iter_mut().zip(&o.key_kz) {
            let (s, co) = (kz * defocus_um).sin_cos();
            *c = Complex32::new(co as f32, s as f32);
        }
        for (c, &key) in self.bin_cis.iter_mut().zip(&o.support_key) {
            *c = self.key_cis[key as usize];
        }
        let (spectra, cis) = (&self.spectra, &self.bin_cis);
        let f = &o.field;
        let fr = &o.frame;
        // The frame's window in the simulated field.
        let (x0, y0) = (
            (fr.x0 as i64 - self.shift_px[0]) as usize,
            (fr.y0 as i64 - self.shift_px[1]) as usize,
        );
        // Without interpolation the field grid is the simulated field: sum the window
        // only; with it, sum the whole field grid and crop after interpolating.
        let window = match f.upsample {
            None => (x0, y0, fr.width, fr.height),
            Some(_) => (0, 0, f.width, f.height),
        };
        let job = |g: usize, w: &mut Worker| {
            w.acc.fill(0.0);
            for (s, spec) in spectra.iter().enumerate().filter(|(s, _)| s % 2 == g) {
                let weight = o.sources[s].weight;
                let fill = |i: usize, row: &mut [Complex32]| {
                    let span = f.row_spans[i];
                    let (a, m) = (span.start, span.start + span.n_pos);
                    let b = m + span.n_neg;
                    let (pos, rest) = row.split_at_mut(span.n_pos);
                    let (gap, neg) = rest.split_at_mut(rest.len() - span.n_neg);
                    for ((r, &v), &c) in pos.iter_mut().zip(&spec[a..m]).zip(&cis[a..m]) {
                        *r = v * c;
                    }
                    gap.fill(Complex32::default());
                    for ((r, &v), &c) in neg.iter_mut().zip(&spec[m..b]).zip(&cis[m..b]) {
                        *r = v * c;
                    }
                };
                f.fft.inverse_rows_accumulate(
                    &mut w.spectrum,
                    &f.rows,
                    fill,
                    weight,
                    &mut w.acc,
                    window,
                    &mut w.block,
                    &mut w.scratch.fft,
                );
            }
        };
        let [w0, w1] = &mut self.workers;
        if self.camera.config.threads >= 2 && spectra.len() > 1 {
            std::thread::scope(|scope| {
                scope.spawn(|| job(1, w1));
                job(0, w0);
            });
        } else {
            job(0, w0);
            job(1, w1);
        }
        for (a, b) in w0.acc.iter_mut().zip(&w1.acc) {
            *a += *b;
        }
        let (w, h) = (o.grid.width, o.grid.height);
        match &f.upsample {
            // acc is the frame window, transposed.
            None => transpose(&w0.acc, &mut self.intensity, fr.width, fr.height),
            Some(up) => {
                // acc is the field-grid intensity, transposed: back to row-major, to the
                // spectrum, onto the simulated field's frequency grid, and back; then
                // the frame's window is cut out.
                let inv = 1.0 / (f.width * f.height) as f32;
                for x in 0..f.width {
                    for y in 0..f.height {
                        self.up_in[y * f.width + x] = Complex32::new(w0.acc[x * f.height + y], 0.0);
                    }
                }
                f.fft
                    .forward(&mut self.up_in, &mut w1.field, &mut w1.scratch.fft);
                for &(lo, hi) in &up.rows {
                    self.up_spec[lo * w..hi * w].fill(Complex32::default());
                }
                for &(m, i) in &up.map {
                    self.up_spec[i as usize] = self.up_in[m as usize] * inv;
                }
                o.fft.inverse_sparse_rows_transposed(
                    &mut self.up_spec,
                    &up.rows,
                    &mut self.up_out,
                    &mut w1.scratch.fft,
                );
                // up_out[x * h + y]: columns x0.. of the field, rows y0.. of each.
                for x in 0..fr.width {
                    let col = &self.up_out[(x + x0) * h + y0..(x + x0) * h + y0 + fr.height];
                    for (r, v) in self.up_re[x * fr.height..(x + 1) * fr.height]
                        .iter_mut()
                        .zip(col)
                    {
                        *r = v.re;
                    }
                }
                transpose(&self.up_re, &mut self.intensity, fr.width, fr.height);
            }
        }
    }

    fn precompute(&mut self, pose: Option<Pose>) -> Result<(), CameraError> {
        let start = Instant::now();
        let body = self.scene.body(pose)?;
        let o: &Optics = &self.camera.optics;
        let g = &o.grid;
        let (w, h) = (g.width, g.height);
        let threads = self.camera.config.threads;
        let mut fields: Vec<Vec<Complex32>> = o
            .sources
            .iter()
            .map(|s| {
                let mut f = Vec::with_capacity(w * h);
                for i in 0..h {
                    for j in 0..w {
                        let cycles = (s.p * j as i64).rem_euclid(w as i64) as f64 / w as f64
                            + (s.q * i as i64).rem_euclid(h as i64) as f64 / h as f64;
                        let (sn, cs) = (2.0 * std::f64::consts::PI * cycles).sin_cos();
                        f.push(Complex32::new(cs as f32, sn as f32));
                    }
                }
                f
            })
            .collect();

        let mut slicer = Slicer::new(&body, g)?;
        let dz = body.slicing.slice_um;
        let mut exit_k = 0i64;
        if let Some((top, bottom)) = slicer.slab_range(self.scene.name())? {
            let mut screen = Screen::default();
            let mut last: Option<(i64, Vec<Complex32>)> = None; // (k, transfer to next)
            let mut prev_k: Option<i64> = None;
            for k in (bottom..=top).rev() {
                if !slicer.screen(k, &mut screen) {
                    continue;
                }
                let transfer = match prev_k {
                    None => None,
                    Some(pk) => {
                        let steps = pk - k;
                        if last.as_ref().map(|l| l.0) != Some(steps) {
                            last = Some((steps, g.transfer(steps as f64 * dz)));
                        }
                        last.as_ref().map(|l| &l.1)
                    }
                };
                let screen = &screen;
                let step = |field: &mut Vec<Complex32>, scratch: &mut PropagationScratch| {
                    if let Some(t) = transfer {
                        propagate(field, t, &o.fft, scratch);
                    }
                    screen.apply(field);
                };
                for_each_field(&mut fields, &mut self.workers, threads, &step);
                prev_k = Some(k);
            }
            exit_k = prev_k.unwrap_or(0);
        }
        let z_exit = exit_k as f64 * dz;

        // Exit spectra times the pupil and the propagation from the exit plane to the
        // reference plane, normalised so that the inverse FFT gives the field.
        let norm = 1.0 / (w * h) as f64;
        let phase: Vec<Complex32> = o
            .key_kz
            .iter()
            .map(|&kz| {
                let (s, c) = (kz * z_exit).sin_cos();
                Complex32::new((c * norm) as f32, (s * norm) as f32)
            })
            .collect();
        let to_spectrum = |field: &mut Vec<Complex32>, scratch: &mut PropagationScratch| {
            o.fft.forward(field, &mut scratch.tmp, &mut scratch.fft);
        };
        for_each_field(&mut fields, &mut self.workers, threads, &to_spectrum);
        self.spectra = fields
            .iter()
            .map(|f| {
                o.support
                    .iter()
                    .zip(&o.support_key)
                    .map(|(&i, &k)| f[i as usize] * phase[k as usize])
                    .collect()
            })
            .collect();
        self.pose = pose;
        self.precompute = start.elapsed();
        Ok(())
    }
}

/// Runs `f` on every field, splitting them by index parity over one or two threads.
fn for_each_field<F>(
    fields: &mut [Vec<Complex32>],
    workers: &mut [Worker; 2],
    threads: usize,
    f: &F,
) where
    F: Fn(&mut Vec<Complex32>, &mut PropagationScratch) + Sync,
{
    let [w0, w1] = workers;
    let (mut even, mut odd): (Vec<_>, Vec<_>) = (Vec::new(), Vec::new());
    for (i, field) in fields.iter_mut().enumerate() {
        if i % 2 == 0 {
            even.push(field);
        } else {
            odd.push(field);
        }
    }
    let run = |group: Vec<&mut Vec<Complex32>>, w: &mut Worker| {
        for field in group {
            f(field, &mut w.scratch);
        }
    };
    if threads >= 2 && !odd.is_empty() {
        std::thread::scope(|scope| {
            scope.spawn(|| run(odd, w1));
            run(even, w0);
        });
    } else {
        run(even, w0);
        run(odd, w1);
    }
}
