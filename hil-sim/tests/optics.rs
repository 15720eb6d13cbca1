//! Physics checks of the simulated microscope camera (issue 3, "Optics").
//!
//! Small grids (128 x 128 at the 100x end, 256 x 256 for the pipette) keep every check
//! to a fraction of a second of rendering; the numbers each asserts are in its comment.

use zfocus_hil_sim::camera::{
    BitDepth, Body, CameraConfig, CustomScene, Material, Microscope, Part, PipetteParams, Pose,
    Scene, SceneRenderer, Shape, Slicing,
};

/// A 128 x 128 camera at 0.1 um per pixel (12.8 um field) in water.
fn small_camera(na: f64, condenser_na: f64, points: usize) -> Microscope {
    let mut c = CameraConfig::oil_100x();
    c.width_px = 128;
    c.height_px = 128;
    c.pixel_um = 10.0;
    c.na = na;
    c.condenser_na = condenser_na;
    c.source_points = points;
    Microscope::new(c).expect("valid test camera")
}

fn thin_slicing() -> Slicing {
    Slicing {
        slice_um: 0.25,
        xy_supersample: 2,
    }
}

/// A weak, smooth phase bump of photoresist with sigma 1 um, `height_um` high (0.05 um
/// is 0.11 rad).
fn phase_bump(height_um: f64) -> Scene {
    Scene::Custom(CustomScene {
        body: Body {
            material: Material {
                index: 1.52,
                extinction: 0.0,
            },
            parts: vec![Part::at(
                Shape::GaussianBump {
                    height_um,
                    sigma_um: 1.0,
                },
                [0.0; 3],
            )],
            slicing: thin_slicing(),
        },
        takes_pose: false,
    })
}

/// A thin absorbing dot (index matched, amplitude ~0.5), radius 0.3 um.
fn absorbing_dot() -> Scene {
    Scene::Custom(CustomScene {
        body: Body {
            material: Material {
                index: 1.33,
                extinction: 0.6,
            },
            parts: vec![Part::at(
                Shape::Cylinder {
                    radius_um: 0.3,
                    height_um: 0.1,
                },
                [0.0, 0.0, -0.05],
            )],
            slicing: thin_slicing(),
        },
        takes_pose: false,
    })
}

fn centre(img: &[f32], w: usize, h: usize) -> f32 {
    img[(h / 2) * w + w / 2]
}

/// Background: the mean of the frame's border rows and columns.
fn border_mean(img: &[f32], w: usize, h: usize) -> f32 {
    let mut s = 0.0;
    let mut n = 0.0;
    for y in 0..h {
        for x in 0..w {
            if x == 0 || y == 0 || x == w - 1 || y == h - 1 {
                s += img[y * w + x];
                n += 1.0;
            }
        }
    }
    s / n
}

/// Radius (um) about the centre that holds half of the absolute intensity change
/// `sum |I - 1|` (a robust spot size: the second moment diverges on a hard pupil's
/// slowly decaying ringing).
fn spot_radius_um(img: &[f32], w: usize, h: usize, dx: f64) -> f64 {
    let mut by_r: Vec<(f64, f64)> = Vec::with_capacity(w * h);
    for y in 0..h {
        for x in 0..w {
            let d = f64::from((img[y * w + x] - 1.0).abs());
            let r = ((x as f64 - (w / 2) as f64).powi(2) + (y as f64 - (h / 2) as f64).powi(2))
                .sqrt()
                * dx;
            by_r.push((r, d));
        }
    }
    by_r.sort_by(|a, b| a.0.total_cmp(&b.0));
    let total: f64 = by_r.iter().map(|p| p.1).sum();
    let mut acc = 0.0;
    for (r, d) in by_r {
        acc += d;
        if acc >= 0.5 * total {
            return r;
        }
    }
    f64::INFINITY
}

/// spec/focus-measures.md `gray_variance`: population variance of the frame.
fn gray_variance(img: &[f64], _w: usize, _h: usize) -> f64 {
    let n = img.len() as f64;
    let mu = img.iter().sum::<f64>() / n;
    img.iter().map(|v| (v - mu).powi(2)).sum::<f64>() / n
}

/// spec/focus-measures.md `tenengrad`: mean over the interior of `Gx^2 + Gy^2`, Sobel.
fn tenengrad(img: &[f64], w: usize, h: usize) -> f64 {
    let at = |x: usize, y: usize| img[y * w + x];
    let mut s = 0.0;
    for y in 1..h - 1 {
        for x in 1..w - 1 {
            let gx = -at(x - 1, y - 1) + at(x + 1, y - 1) - 2.0 * at(x - 1, y) + 2.0 * at(x + 1, y)
                - at(x - 1, y + 1)
                + at(x + 1, y + 1);
            let gy = -at(x - 1, y - 1) - 2.0 * at(x, y - 1) - at(x + 1, y - 1)
                + at(x - 1, y + 1)
                + 2.0 * at(x, y + 1)
                + at(x + 1, y + 1);
            s += gx * gx + gy * gy;
        }
    }
    s / ((w - 2) * (h - 2)) as f64
}

fn window(img: &[f64], w: usize, x0: usize, y0: usize, side: usize) -> Vec<f64> {
    (y0..y0 + side)
        .flat_map(|y| (x0..x0 + side).map(move |x| img[y * w + x]))
        .collect()
}

#[test]
fn an_in_focus_phase_object_is_invisible_with_an_unlimited_pupil() {
    // NA = n_medium: the pupil passes every propagating wave. The bump is 0.01 um high
    // (0.022 rad), thin against the 0.25 um screen spacing: the 2% of its phase that the
    // hat puts on the screen above the reference plane (it is not infinitely thin)
    // leaves a residual contrast of about (dz / k) 4 phi h / (2 dz sigma^2) = 3e-5.
    let cam = small_camera(1.33, 0.5, 12);
    let mut r = SceneRenderer::new(phase_bump(0.01), &cam).unwrap();
    let img = r.intensity(0.0, None).unwrap();
    let contrast = img.iter().map(|v| (v - 1.0).abs()).fold(0.0f32, f32::max);
    println!("in-focus phase bump: max |I - 1| = {contrast:e}");
    assert!(contrast < 1e-4, "max |I - 1| = {contrast}");
    // Out of focus the same object is plainly visible.
    let img = r.intensity(1.0, None).unwrap();
    let contrast = img.iter().map(|v| (v - 1.0).abs()).fold(0.0f32, f32::max);
    println!("the same bump 1 um out of focus: max |I - 1| = {contrast:e}");
    assert!(contrast > 2e-3, "defocused contrast {contrast}");
}

#[test]
fn a_weak_phase_object_reverses_contrast_through_focus() {
    let cam = small_camera(1.3, 0.5, 12);
    let mut r = SceneRenderer::new(phase_bump(0.05), &cam).unwrap();
    for d in [0.25, 0.5, 1.0] {
        let above = {
            let img = r.intensity(d, None).unwrap();
            centre(img, 128, 128) - border_mean(img, 128, 128)
        };
        let below = {
            let img = r.intensity(-d, None).unwrap();
            centre(img, 128, 128) - border_mean(img, 128, 128)
        };
        println!("phase bump at d = +-{d}: centre contrast {above:+.4} / {below:+.4}");
        // A higher-index bump is a weak converging lens: light gathers beyond it, so
        // with the object beyond the focal plane (d > 0, forward propagation) its centre
        // is bright, and dark at -d.
        assert!(above > 2e-3 && below < -2e-3, "d {d}: {above} vs {below}");
    }
}

#[test]
fn blur_grows_with_defocus_and_with_na() {
    // Beyond the depth of field (lambda n / NA^2 = 1.5 um at NA 0.7) the geometric blur
    // |d| tan(asin(NA / n)) takes over; within it the spot barely changes.
    let dx = 0.1;
    let mut by_d = Vec::new();
    let cam = small_camera(0.7, 0.3, 12);
    let mut r = SceneRenderer::new(absorbing_dot(), &cam).unwrap();
    let ds = [0.0, 2.0, 3.0, 4.0, 5.0];
    for d in ds {
        let plus = spot_radius_um(r.intensity(d, None).unwrap(), 128, 128, dx);
        let minus = spot_radius_um(r.intensity(-d, None).unwrap(), 128, 128, dx);
        by_d.push((plus, minus));
    }
    println!("NA 0.7, |d| = {ds:?} um: half-change radius (+d, -d) {by_d:.3?} um");
    assert!(
        by_d.windows(2).all(|p| p[1].0 > p[0].0 && p[1].1 > p[0].1),
        "{by_d:?}"
    );
    let mut by_na = Vec::new();
    let nas = [0.4, 0.7, 1.0, 1.3];
    for na in nas {
        let cam = small_camera(na, 0.3, 12);
        let mut r = SceneRenderer::new(absorbing_dot(), &cam).unwrap();
        by_na.push(spot_radius_um(
            r.intensity(3.0, None).unwrap(),
            128,
            128,
            dx,
        ));
    }
    println!("d = 3 um, NA = {nas:?}: half-change radius {by_na:.3?} um");
    assert!(by_na.windows(2).all(|p| p[1] > p[0]), "{by_na:?}");
}

#[test]
fn frames_are_deterministic_and_honour_the_bit_depth() {
    for bits in [BitDepth::Eight, BitDepth::Twelve, BitDepth::Sixteen] {
        let mut c = CameraConfig::oil_100x();
        c.width_px = 64;
        c.height_px = 64;
        c.bit_depth = bits;
        c.exposure = 1.0; // the bright rim of a phase object clips
        let cam = Microscope::new(c).unwrap();
        let scene = Scene::by_name("robot-b").unwrap();
        let pose = Some(Pose {
            pitch_deg: 20.0,
            roll_deg: -10.0,
            yaw_deg: 30.0,
        });
        let mut a = SceneRenderer::new(scene.clone(), &cam).unwrap();
        let mut b = SceneRenderer::new(scene, &cam).unwrap();
        let fa = a.render(0.3, pose, 42).unwrap();
        let fb = b.render(0.3, pose, 42).unwrap();
        assert_eq!(fa, fb, "same seed, same inputs, same bytes");
        let fc = b.render(0.3, pose, 43).unwrap();
        assert_ne!(fa.pixels, fc.pixels, "another seed, other noise");
        assert_eq!(fa.bit_depth, bits.bits());
        assert!(fa.pixels.iter().all(|&p| p <= bits.max_value()));
        assert!(
            fa.pixels.contains(&bits.max_value()),
            "overexposed pixels clip"
        );
    }
}

#[test]
fn one_and_two_threads_give_the_same_bytes() {
    let mut c = CameraConfig::oil_100x();
    c.width_px = 64;
    c.height_px = 64;
    let mut one = c.clone();
    one.threads = 1;
    let scene = Scene::by_name("platform-b").unwrap();
    let f2 = SceneRenderer::new(scene.clone(), &Microscope::new(c).unwrap())
        .unwrap()
        .render(-1.0, None, 5)
        .unwrap();
    let f1 = SceneRenderer::new(scene, &Microscope::new(one).unwrap())
        .unwrap()
        .render(-1.0, None, 5)
        .unwrap();
    assert_eq!(f1, f2);
}

/// The tilted pipette (default geometry: 35 degrees, 2.5 degree taper, ~1 um opening)
/// on a 256 x 256 crop of the 4x camera (416 um field), tip 120 um left of centre, so
/// 328 um of body rises to the right edge (230 um above the tip at the edge). Returns
/// the tip defocus of each frame and, per frame, `[tip-window tenengrad, whole-image
/// gray variance, whole-image tenengrad]` on the 8-bit frames.
fn pipette_sweep() -> (Vec<f64>, Vec<[f64; 3]>) {
    let mut c = CameraConfig::air_4x();
    c.width_px = 256;
    c.height_px = 256;
    let cam = Microscope::new(c).unwrap();
    let params = PipetteParams {
        tip_um: [-120.0, 0.0],
        ..PipetteParams::default()
    };
    let mut r = SceneRenderer::new(Scene::Pipette(params), &cam).unwrap();
    let (w, h) = (256, 256);
    // Tip at column 128 - 120 / 1.625 = 54, row 128: a 24 x 24 px (39 um) window from
    // 13 um before the tip to 26 um along the body.
    let (tx, ty, side) = (54 - 8, 128 - 12, 24);
    let mut ds = Vec::new();
    let mut measures = Vec::new();
    for k in -20..=15 {
        let d = 10.0 * k as f64;
        let frame = r.render(d, None, 7).unwrap();
        let img: Vec<f64> = frame.pixels.iter().map(|&p| f64::from(p)).collect();
        let win = window(&img, w, tx, ty, side);
        ds.push(d);
        measures.push([
            tenengrad(&win, side, side),
            gray_variance(&img, w, h),
            tenengrad(&img, w, h),
        ]);
    }
    (ds, measures)
}

#[test]
fn the_tilted_pipette_tip_is_sharp_only_at_its_own_focus() {
    // Paper 2, Fig. 4: the classical measures peak where the wide body is in focus
    // (60-90 um off in the paper), not the tip. Here the body rises 230 um within the
    // field, so they peak further off; the tip window peaks at the tip's own focus.
    let dof = CameraConfig::air_4x().depth_of_field_um(); // 59.9 um
    let (ds, m) = pipette_sweep();
    println!("tip defocus | tip-window tenengrad | image gray variance | image tenengrad");
    for (d, v) in ds.iter().zip(&m) {
        println!("{d:+7.1} um | {:10.1} | {:8.2} | {:8.1}", v[0], v[1], v[2]);
    }
    let peak = |i: usize| {
        let k = (0..m.len())
            .max_by(|&a, &b| m[a][i].total_cmp(&m[b][i]))
            .unwrap();
        (ds[k], m[k][i])
    };
    let (tip_d, tip_max) = peak(0);
    let (var_d, _) = peak(1);
    let (ten_d, _) = peak(2);
    println!("peaks: tip window {tip_d} um, gray variance {var_d} um, tenengrad {ten_d} um (DOF {dof:.1} um)");
    assert!(tip_d.abs() <= dof, "the tip window peaks at {tip_d} um");
    // Sharp only there: more than 2 DOF away the window keeps under 60% of its peak.
    let far = ds
        .iter()
        .zip(&m)
        .filter(|(d, _)| d.abs() > 2.0 * dof)
        .map(|(_, v)| v[0])
        .fold(0.0, f64::max);
    println!(
        "tip window beyond 2 DOF: at most {:.0}% of its peak",
        100.0 * far / tip_max
    );
    assert!(far < 0.6 * tip_max, "{far} vs {tip_max}");
    // The classical whole-image measures peak with the focal plane above the tip, on
    // the body, more than 2 DOF away from the tip's focus.
    for (name, d) in [("gray variance", var_d), ("tenengrad", ten_d)] {
        assert!(d < -2.0 * dof, "{name} peaks at {d} um");
    }
}

/// Largest deviation from the background (1) and standard deviation of the noise-free
/// intensity over the `cols` columns at the left edge of a `w`-wide frame.
fn left_strip(img: &[f32], w: usize, cols: usize) -> (f64, f64) {
    let strip: Vec<f64> = img
        .chunks(w)
        .flat_map(|row| row[..cols].iter().map(|&v| f64::from(v)))
        .collect();
    let mean = strip.iter().sum::<f64>() / strip.len() as f64;
    let std = (strip.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / strip.len() as f64).sqrt();
    let dev = strip.iter().map(|v| (v - 1.0).abs()).fold(0.0, f64::max);
    (dev, std)
}

#[test]
fn the_pipette_does_not_wrap_around_to_the_far_edge() {
    // Issue 3, wrap-around: the pipette leaves the frame at the right edge, 230 um above
    // its tip (256 x 256 crop of the 4x camera, tip 120 um left of centre). The
    // propagation is periodic over the simulated field, so without a guard band the
    // defocused body at the right edge reappears at the left edge, 88 um from the tip.
    // With the preset's guard band the left edge stays background: its noise-free
    // intensity stays within one sigma of the sensor noise of the background (shot and
    // read noise, 1.3%), and its standard deviation under a quarter of that.
    let params = PipetteParams {
        tip_um: [-120.0, 0.0],
        ..PipetteParams::default()
    };
    let (w, cols) = (256, 16);
    let strips = |guard_px: usize| -> Vec<(f64, f64)> {
        let mut c = CameraConfig::air_4x();
        c.width_px = w;
        c.height_px = w;
        c.guard_px = guard_px;
        let cam = Microscope::new(c).unwrap();
        let mut r = SceneRenderer::new(Scene::Pipette(params.clone()), &cam).unwrap();
        [-120.0, 0.0, 120.0]
            .iter()
            .map(|&d| left_strip(r.intensity(d, None).unwrap(), w, cols))
            .collect()
    };
    let guard = CameraConfig::air_4x().guard_px;
    let (with, without) = (strips(guard), strips(0));
    println!("left {cols} columns at d = -120, 0, +120 um, (max |I - 1|, std):");
    println!("  guard {guard} px: {with:.4?}");
    println!("  no guard: {without:.4?}");
    let c = CameraConfig::air_4x();
    let background_e = c.exposure * c.full_well_e;
    let noise = (background_e + c.read_noise_e.powi(2)).sqrt() / background_e;
    println!("  sensor noise of the background: {noise:.4}");
    for &(dev, std) in &with {
        assert!(dev < noise && std < 0.25 * noise, "{dev} {std} vs {noise}");
    }
    // The check sees the wrap-around where there is one: structure above the noise.
    for &(_, std) in &without {
        assert!(std > noise, "{std} vs {noise}");
    }
}
