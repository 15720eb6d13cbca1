//! Frame sources and writers (issue 3): TIFF stacks and PNG folders written and read
//! back, the errors bad files get, and (with the `sim` feature) the simulated camera
//! bound to the rig and the `zfocus sim` commands end to end.

use std::fs::File;
use std::io::BufWriter;
use std::path::Path;

use crate::support::Scratch;
use tiff::encoder::{colortype, TiffEncoder};
use tiff::tags::Tag;
use zfocus::frames::write::{write_png, ImageJMeta, StackAxis};
use zfocus::frames::{
    Frame, FrameError, FrameNote, FrameSource, ImageFolder, Pixels, TiffStack, TiffStackWriter,
    WriteError,
};

/// A scratch folder for one test (see [`Scratch`]).
fn scratch(name: &str) -> Scratch {
    Scratch::new(&format!("frames-{name}"))
}

#[test]
fn scratch_folders_are_removed_when_the_test_ends() {
    // Issue 3: tests left /tmp/zfocus-frames-* folders behind.
    let dir = scratch("cleanup");
    std::fs::write(dir.join("f.txt"), b"x").unwrap();
    let path = dir.to_path_buf();
    assert!(path.join("f.txt").is_file());
    drop(dir);
    assert!(!path.exists(), "{} is left behind", path.display());
}

fn frame(index: usize, w: u32, h: u32, pixels: Pixels, bit_depth: u8) -> Frame {
    Frame {
        index,
        timestamp_s: 0.0,
        width_px: w,
        height_px: h,
        bit_depth,
        pixels,
        truth: None,
        notes: Vec::new(),
    }
}

/// A pattern that differs per frame and per pixel, covering the whole value range.
fn gray8(index: usize, w: u32, h: u32) -> Frame {
    let px = (0..w * h)
        .map(|i| ((i as usize * 7 + index * 31) % 256) as u8)
        .collect();
    frame(index, w, h, Pixels::Gray8(px), 8)
}

fn gray16(index: usize, w: u32, h: u32) -> Frame {
    let px = (0..w * h)
        .map(|i| ((i as usize * 2_654_435_761 + index * 40_503) % 65_536) as u16)
        .collect();
    frame(index, w, h, Pixels::Gray16(px), 16)
}

fn write_stack(path: &Path, frames: &[Frame], imagej: Option<ImageJMeta>) {
    let mut w = TiffStackWriter::create(path, imagej).expect("create");
    for f in frames {
        w.write(f).expect("write");
    }
    assert_eq!(w.finish().expect("finish"), frames.len());
}

#[test]
fn eight_and_sixteen_bit_stacks_round_trip_byte_identical() {
    let dir = scratch("round-trip");
    for (name, frames) in [
        (
            "s8.tif",
            (0..5).map(|i| gray8(i, 37, 23)).collect::<Vec<_>>(),
        ),
        ("s16.tif", (0..4).map(|i| gray16(i, 64, 48)).collect()),
    ] {
        let path = dir.join(name);
        write_stack(&path, &frames, None);
        let mut stack = TiffStack::open(&path).expect("open");
        assert_eq!(stack.len(), frames.len());
        let back = stack.read_all().expect("read");
        assert_eq!(back.len(), frames.len(), "{name}");
        for (a, b) in frames.iter().zip(&back) {
            assert_eq!(b.index, a.index);
            assert_eq!((b.width_px, b.height_px), (a.width_px, a.height_px));
            assert_eq!(b.pixels, a.pixels, "{name} frame {}", a.index);
            assert_eq!(b.bit_depth, a.bit_depth);
            // No capture times in the file: assumed 1 s apart, and said so.
            assert_eq!(b.timestamp_s, a.index as f64);
            assert!(b.notes.contains(&FrameNote::TimestampAssumed));
        }
        // Writing is deterministic: the same frames give the same file, byte for byte.
        let again = dir.join(format!("again-{name}"));
        write_stack(&again, &frames, None);
        assert_eq!(
            std::fs::read(&path).unwrap(),
            std::fs::read(&again).unwrap()
        );
    }
}

#[test]
fn imagej_metadata_sets_the_frame_interval() {
    let dir = scratch("imagej");
    let path = dir.join("video.tif");
    let frames: Vec<Frame> = (0..3).map(|i| gray8(i, 16, 16)).collect();
    write_stack(
        &path,
        &frames,
        Some(ImageJMeta {
            frames: 3,
            axis: StackAxis::Time { interval_s: 0.02 },
            pixel_um: Some(0.065),
        }),
    );
    let back = TiffStack::open(&path).unwrap().read_all().unwrap();
    let times: Vec<f64> = back.iter().map(|f| f.timestamp_s).collect();
    assert_eq!(times, [0.0, 0.02, 0.04]);
    assert!(
        back.iter().all(|f| f.notes.is_empty()),
        "{:?}",
        back[0].notes
    );
    assert_eq!(back[2].pixels, frames[2].pixels);
}

/// Pages written by the `tiff` encoder with its own settings: several strips per page,
/// and Micro-Manager's per-page JSON with the capture time.
#[test]
fn multi_strip_pages_and_micro_manager_times_are_read() {
    let dir = scratch("mm");
    let path = dir.join("mm.ome.tif");
    let frames: Vec<Frame> = (0..3).map(|i| gray16(i, 40, 30)).collect();
    {
        let mut enc = TiffEncoder::new(BufWriter::new(File::create(&path).unwrap())).unwrap();
        for (i, f) in frames.iter().enumerate() {
            let Pixels::Gray16(px) = &f.pixels else {
                unreachable!()
            };
            let mut image = enc.new_image::<colortype::Gray16>(40, 30).unwrap();
            image.rows_per_strip(7).unwrap(); // 5 strips, the last one short
            let json = format!(
                "{{\"ElapsedTime-ms\": {}, \"Camera\": \"sim\"}}",
                100.0 + 20.0 * i as f64
            );
            image
                .encoder()
                .write_tag(Tag::Unknown(51123), json.as_str())
                .unwrap();
            image.write_data(px).unwrap();
        }
    }
    let back = TiffStack::open(&path).unwrap().read_all().unwrap();
    assert_eq!(back.len(), 3);
    for (a, b) in frames.iter().zip(&back) {
        assert_eq!(a.pixels, b.pixels);
    }
    let times: Vec<f64> = back.iter().map(|f| f.timestamp_s).collect();
    assert_eq!(times, [0.1, 0.12, 0.14]);
    assert!(back[0].notes.is_empty());
}

/// ImageJ writes stacks over 4 GiB with one IFD and `images=N` in the description, the
/// pages following each other. Built by hand here (big-endian, as ImageJ writes).
#[test]
fn contiguous_imagej_stacks_are_read_page_by_page() {
    let (w, h, n) = (4u32, 3u32, 3usize);
    let desc = format!("ImageJ=1.54f\nimages={n}\nslices={n}\nloop=false\n\0");
    let entries: u16 = 9;
    let ifd_offset = 8u32;
    let ifd_len = 2 + 12 * u32::from(entries) + 4;
    let desc_offset = ifd_offset + ifd_len;
    let data_offset = desc_offset + desc.len() as u32;
    let page_bytes = w * h * 2;
    let mut b: Vec<u8> = Vec::new();
    b.extend_from_slice(b"MM\0\x2a");
    b.extend_from_slice(&ifd_offset.to_be_bytes());
    b.extend_from_slice(&entries.to_be_bytes());
    let mut entry = |tag: u16, ty: u16, count: u32, value: u32| {
        b.extend_from_slice(&tag.to_be_bytes());
        b.extend_from_slice(&ty.to_be_bytes());
        b.extend_from_slice(&count.to_be_bytes());
        if ty == 3 && count == 1 {
            // SHORT values sit left-justified in the 4-byte field.
            b.extend_from_slice(&(value as u16).to_be_bytes());
            b.extend_from_slice(&[0, 0]);
        } else {
            b.extend_from_slice(&value.to_be_bytes());
        }
    };
    entry(256, 4, 1, w); // ImageWidth
    entry(257, 4, 1, h); // ImageLength
    entry(258, 3, 1, 16); // BitsPerSample
    entry(259, 3, 1, 1); // Compression: none
    entry(262, 3, 1, 1); // BlackIsZero
    entry(270, 2, desc.len() as u32, desc_offset); // ImageDescription
    entry(273, 4, 1, data_offset); // StripOffsets
    entry(278, 4, 1, h); // RowsPerStrip
    entry(279, 4, 1, page_bytes); // StripByteCounts (first page only)
    b.extend_from_slice(&0u32.to_be_bytes()); // no next IFD
    b.extend_from_slice(desc.as_bytes());
    for page in 0..n as u16 {
        for i in 0..(w * h) as u16 {
            b.extend_from_slice(&(1000 * page + i).to_be_bytes());
        }
    }
    let dir = scratch("contiguous");
    let path = dir.join("big.tif");
    std::fs::write(&path, &b).unwrap();
    let mut stack = TiffStack::open(&path).unwrap();
    assert_eq!(stack.len(), 3);
    let back = stack.read_all().unwrap();
    assert_eq!(back.len(), 3);
    assert_eq!(back[2].pixels.get(0), Some(2000));
    assert_eq!(back[2].pixels.get(11), Some(2011));
    assert_eq!(back[1].pixel(1, 0), Some(1001));
}

#[test]
fn a_folder_is_read_in_natural_order_png_and_tiff_alike() {
    let dir = scratch("folder");
    // Frames numbered by their value so the order shows.
    let f = |v: u8| frame(0, 8, 4, Pixels::Gray8(vec![v; 32]), 8);
    for (name, v) in [("file10.png", 10), ("file2.png", 2), ("file1.png", 1)] {
        write_png(dir.join(name), &f(v)).unwrap();
    }
    write_stack(&dir.join("file3.tif"), &[f(3), f(4)], None);
    std::fs::write(dir.join("labels.csv"), "not an image\n").unwrap();
    let mut folder = ImageFolder::open(&dir).unwrap();
    let names: Vec<String> = folder
        .files()
        .iter()
        .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names, ["file1.png", "file2.png", "file3.tif", "file10.png"]);
    let frames = folder.read_all().unwrap();
    let values: Vec<u16> = frames.iter().map(|f| f.pixels.get(0).unwrap()).collect();
    // The two-page TIFF contributes both its pages, in place.
    assert_eq!(values, [1, 2, 3, 4, 10]);
    let indices: Vec<usize> = frames.iter().map(|f| f.index).collect();
    assert_eq!(indices, [0, 1, 2, 3, 4]);
}

#[test]
fn sixteen_bit_pngs_round_trip() {
    let dir = scratch("png16");
    let f = gray16(0, 33, 17);
    write_png(dir.join("a.png"), &f).unwrap();
    let back = ImageFolder::open(&dir).unwrap().read_all().unwrap();
    assert_eq!(back.len(), 1);
    assert_eq!(back[0].pixels, f.pixels);
    assert_eq!(back[0].bit_depth, 16);
    let f = gray8(0, 33, 17);
    write_png(dir.join("a.png"), &f).unwrap();
    let back = ImageFolder::open(&dir).unwrap().read_all().unwrap();
    assert_eq!(back[0].pixels, f.pixels);
}

#[test]
fn colour_frames_become_gray_with_a_note() {
    let dir = scratch("colour");
    // RGB TIFF page: pure red and a gray pixel.
    let path = dir.join("rgb.tif");
    {
        let mut enc = TiffEncoder::new(BufWriter::new(File::create(&path).unwrap())).unwrap();
        enc.write_image::<colortype::RGB8>(2, 1, &[255, 0, 0, 90, 90, 90])
            .unwrap();
    }
    let back = TiffStack::open(&path).unwrap().read_all().unwrap();
    assert_eq!(back[0].pixels, Pixels::Gray8(vec![76, 90]));
    assert!(back[0].notes.contains(&FrameNote::ConvertedToGray {
        from: "RGB 8-bit".into()
    }));
    // RGBA PNG in a folder.
    let png_dir = scratch("colour-png");
    image::RgbaImage::from_raw(1, 1, vec![0, 255, 0, 255])
        .unwrap()
        .save(png_dir.join("g.png"))
        .unwrap();
    let back = ImageFolder::open(&png_dir).unwrap().read_all().unwrap();
    assert_eq!(back[0].pixels, Pixels::Gray8(vec![150]));
    assert!(
        matches!(&back[0].notes[0], FrameNote::ConvertedToGray { from } if from == "RGBA 8-bit")
    );
}

#[test]
fn errors_name_the_file_and_the_frame() {
    let dir = scratch("errors");

    // A file that is not there.
    let missing = dir.join("missing.tif");
    let e = TiffStack::open(&missing).expect_err("missing");
    assert!(
        matches!(
            e,
            FrameError::Input(zfocus::infile::InputError::Unreadable { .. })
        ),
        "{e:?}"
    );
    assert!(
        e.to_string()
            .starts_with(&format!("cannot read {}: ", missing.display())),
        "{e}"
    );

    // A file that is not a TIFF.
    let junk = dir.join("junk.tif");
    std::fs::write(&junk, b"this is not a TIFF file at all").unwrap();
    let e = TiffStack::open(&junk).expect_err("junk");
    assert!(
        matches!(e, FrameError::Undecodable { frame: None, .. }),
        "{e:?}"
    );
    assert!(
        e.to_string()
            .starts_with(&format!("cannot decode {}: ", junk.display())),
        "{e}"
    );

    // A 32-bit float page (ImageJ's "32-bit" type), as the second frame.
    let float = dir.join("float.tif");
    {
        let mut enc = TiffEncoder::new(BufWriter::new(File::create(&float).unwrap())).unwrap();
        enc.write_image::<colortype::Gray8>(2, 2, &[1, 2, 3, 4])
            .unwrap();
        enc.write_image::<colortype::Gray32Float>(2, 2, &[0.5; 4])
            .unwrap();
    }
    let mut stack = TiffStack::open(&float).unwrap();
    assert!(stack.next_frame().unwrap().is_some());
    let e = stack.next_frame().expect_err("float");
    assert!(
        matches!(e, FrameError::UnsupportedPixels { frame: 1, .. }),
        "{e:?}"
    );
    assert_eq!(
        e.to_string(),
        format!(
            "{}, frame 1: unsupported pixel type 32-bit gray (32-bit float): zfocus reads 8- or \
             16-bit unsigned gray (colour is converted to gray); convert the file, e.g. in ImageJ \
             with Image > Type > 16-bit",
            float.display()
        )
    );

    // Pages of different sizes in one stack.
    let mixed = dir.join("mixed.tif");
    {
        let mut enc = TiffEncoder::new(BufWriter::new(File::create(&mixed).unwrap())).unwrap();
        enc.write_image::<colortype::Gray16>(16, 16, &[0; 256])
            .unwrap();
        enc.write_image::<colortype::Gray16>(16, 16, &[0; 256])
            .unwrap();
        enc.write_image::<colortype::Gray16>(32, 16, &[0; 512])
            .unwrap();
    }
    let e = TiffStack::open(&mixed)
        .unwrap()
        .read_all()
        .expect_err("mixed");
    assert_eq!(
        e.to_string(),
        format!(
            "{}, frame 2: 32x16 px, but frame 0 is 16x16 px; all frames of one stack must have one size",
            mixed.display()
        )
    );

    // Images of different sizes in one folder: the error names the odd file.
    let folder = scratch("errors-folder");
    write_png(folder.join("a1.png"), &gray8(0, 8, 8)).unwrap();
    write_png(folder.join("a2.png"), &gray8(0, 8, 9)).unwrap();
    let e = ImageFolder::open(&folder)
        .unwrap()
        .read_all()
        .expect_err("sizes");
    assert!(
        matches!(e, FrameError::SizeMismatch { frame: 1, .. }),
        "{e:?}"
    );
    assert!(
        e.to_string()
            .contains("a2.png, frame 1: 8x9 px, but frame 0 is 8x8 px"),
        "{e}"
    );

    // A PNG that is not one.
    let bad_png = scratch("errors-png");
    std::fs::write(bad_png.join("x.png"), b"\x89PNG broken").unwrap();
    let e = ImageFolder::open(&bad_png)
        .unwrap()
        .read_all()
        .expect_err("bad png");
    assert!(e.to_string().contains("x.png"), "{e}");

    // A folder without images, and one that does not exist.
    let empty = scratch("errors-empty");
    let e = ImageFolder::open(&empty).expect_err("empty");
    assert_eq!(
        e.to_string(),
        format!("{} holds no .png, .tif or .tiff images", empty.display())
    );
    assert!(matches!(
        ImageFolder::open(empty.join("nope")).err(),
        Some(FrameError::Unreadable { .. })
    ));
}

#[test]
fn a_stack_writer_refuses_odd_frames() {
    let dir = scratch("writer");
    let path = dir.join("w.tif");
    let mut w = TiffStackWriter::create(&path, None).unwrap();
    w.write(&gray8(0, 8, 8)).unwrap();
    let e = w.write(&gray16(1, 8, 8)).unwrap_err();
    assert!(matches!(e, WriteError::Mismatch { frame: 1, .. }));
    assert_eq!(
        e.to_string(),
        format!(
            "{}, frame 1: 8x8 px 16-bit, but the stack's first frame is 8x8 px 8-bit; a stack's \
             frames must share one size and pixel type",
            path.display()
        )
    );
    // Missing folders are created; a folder that cannot be (a file is in the way) is named.
    let blocker = dir.join("a-file");
    std::fs::write(&blocker, b"x").unwrap();
    let e = TiffStackWriter::create(blocker.join("w.tif"), None)
        .err()
        .unwrap();
    assert!(e.to_string().starts_with("cannot write "), "{e}");
}

#[cfg(feature = "sim")]
mod sim {
    use zfocus::frames::{FrameSource, ImageFolder, Sidecar, TiffStack};
    use zfocus::sim::camera::{
        renderer_for, FixedStage, Mount, RigStage, SimCamera, SimCameraConfig, StageFn,
    };
    use zfocus::{Axis, AxisSelect, Stage};
    use zfocus_hil_sim::camera::{Scene, Trajectory};
    use zfocus_hil_sim::SimConfig;

    use super::scratch;

    fn config(frames: usize, focal_plane_z_um: f64) -> SimCameraConfig {
        SimCameraConfig {
            object: Trajectory::Static { z_um: 0.0 },
            focal_plane_z_um,
            mount: Mount::Piezo,
            pose: None,
            fps: 100.0,
            frames: Some(frames),
            seed: 3,
        }
    }

    #[test]
    fn the_camera_renders_the_stage_position_at_exposure_time() {
        let renderer = renderer_for(Scene::by_name("platform-a").unwrap()).unwrap();
        // The stage ramps at 10 um/s: frame i (t = i / 100 s) sees 0.1 * i um.
        let mut cam = SimCamera::new(renderer, StageFn(|t: f64| (10.0 * t, 0.0)), config(3, 0.05));
        assert_eq!(cam.remaining(), Some(3));
        let frames = cam.read_all().unwrap();
        assert_eq!(frames.len(), 3);
        for (i, f) in frames.iter().enumerate() {
            let truth = f.truth.unwrap();
            assert!((f.timestamp_s - i as f64 / 100.0).abs() < 1e-12);
            assert!((truth.stage_z_um.unwrap() - 0.1 * i as f64).abs() < 1e-12);
            assert!((truth.defocus_um - (0.1 * i as f64 - 0.05)).abs() < 1e-12);
            assert_eq!((f.width_px, f.height_px, f.bit_depth), (256, 256, 8));
        }
        // Deterministic: the same set-up renders the same bytes.
        let renderer = renderer_for(Scene::by_name("platform-a").unwrap()).unwrap();
        let again = SimCamera::new(renderer, StageFn(|t: f64| (10.0 * t, 0.0)), config(3, 0.05))
            .read_all()
            .unwrap();
        assert_eq!(frames[2].pixels, again[2].pixels);
    }

    #[test]
    fn the_camera_follows_the_simulated_rigs_true_piezo() {
        let sim = zfocus::sim::SimSession::stepped().expect("rig");
        let rig = sim.rig();
        let mut stage = sim.stage().expect("open");
        stage.move_to(Axis::Piezo, 42.0).expect("move");
        stage
            .wait_settled(AxisSelect::One(Axis::Piezo), 2.0)
            .expect("settles");
        let renderer = renderer_for(Scene::by_name("platform-b").unwrap()).unwrap();
        // Focal plane at 42 um: the platform should be within nanometres of focus.
        let mut cam = SimCamera::new(renderer, RigStage::new(rig), config(2, 42.0));
        let frames = cam.read_all().unwrap();
        for f in &frames {
            let t = f.truth.unwrap();
            assert!((t.stage_z_um.unwrap() - 42.0).abs() < 0.01, "{t:?}");
            assert!(t.defocus_um.abs() < 0.01, "{t:?}");
        }
        // Real-time rig: the timestamps are the rig's, and they advance.
        assert!(frames[1].timestamp_s >= frames[0].timestamp_s);
    }

    #[test]
    fn on_the_stepped_clock_the_rig_is_advanced_to_each_exposure() {
        let sim = zfocus::sim::SimSession::spawn(SimConfig::stepped()).expect("rig");
        let rig = sim.rig();
        let start = rig.now().as_micros();
        let renderer = renderer_for(Scene::by_name("platform-a").unwrap()).unwrap();
        let mut cam = SimCamera::new(renderer, RigStage::new(rig), config(4, 0.0));
        let frames = cam.read_all().unwrap();
        let times: Vec<f64> = frames.iter().map(|f| f.timestamp_s).collect();
        assert_eq!(times, [0.0, 0.01, 0.02, 0.03]);
        assert_eq!(rig.now().as_micros() - start, 30_000);
    }

    #[test]
    fn robot_frames_carry_their_pose() {
        let renderer = renderer_for(Scene::by_name("robot-b").unwrap()).unwrap();
        let pose = zfocus::frames::Pose {
            pitch_deg: 10.0,
            roll_deg: -5.0,
            yaw_deg: 30.0,
        };
        let mut c = config(1, 0.0);
        c.pose = Some(pose);
        let f = SimCamera::new(
            renderer,
            FixedStage {
                piezo_um: 0.5,
                manipulator_um: 0.0,
            },
            c,
        )
        .next_frame()
        .unwrap()
        .unwrap();
        assert_eq!(f.truth.unwrap().pose, Some(pose));
        assert_eq!(f.truth.unwrap().defocus_um, 0.5);
    }

    use crate::support::{one_json_object, zfocus};

    #[test]
    fn sim_frame_writes_one_png() {
        let dir = scratch("cli-frame");
        let out = dir.join("frame.png");
        let o = zfocus(&[
            "sim",
            "frame",
            "--scene",
            "platform-a",
            "--defocus-um",
            "0.5",
            "--out",
            out.to_str().unwrap(),
            "--json",
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let v = one_json_object(&o);
        assert_eq!(v["command"], "sim frame");
        assert_eq!(v["frames"], 1);
        assert_eq!(v["width_px"], 256);
        let img = image::open(&out).expect("a PNG").to_luma8();
        assert_eq!(img.dimensions(), (256, 256));
        // Not blank: the platform is there.
        let (lo, hi) = img
            .pixels()
            .fold((255u8, 0u8), |(lo, hi), p| (lo.min(p.0[0]), hi.max(p.0[0])));
        assert!(hi - lo > 30, "contrast {lo}..{hi}");
    }

    #[test]
    fn sim_stack_writes_the_frames_and_their_csv() {
        let dir = scratch("cli-stack");
        let out = dir.join("sub/stack.tif");
        let o = zfocus(&[
            "sim",
            "stack",
            "--scene",
            "platform-a",
            "--z-from-um",
            "-1",
            "--z-to-um",
            "1",
            "--step-um",
            "0.5",
            "--seed",
            "1",
            "--out",
            out.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        // Not a terminal: no progress bar, one line of text.
        assert_eq!(String::from_utf8_lossy(&o.stderr), "");
        let text = String::from_utf8_lossy(&o.stdout);
        assert!(
            text.starts_with("sim stack: 5 frames of platform-a (256x256 px, 8-bit"),
            "{text}"
        );

        let frames = TiffStack::open(&out).unwrap().read_all().unwrap();
        assert_eq!(frames.len(), 5);
        // Issue 3: the stack is a piezo sweep of the simulated rig about its focal plane
        // (the piezo's mid-travel, 50 um): stage_z_um is the rig's true piezo position at
        // each exposure, within the piezo's 5 nm of the commanded 50 + z, and the
        // defocus is that position minus 50 um.
        let csv = std::fs::read_to_string(dir.join("sub/stack.csv")).unwrap();
        let mut lines = csv.lines();
        assert_eq!(lines.next(), Some("frame,time_s,stage_z_um,defocus_um"));
        let rows: Vec<Vec<f64>> = lines
            .map(|l| l.split(',').map(|v| v.parse().unwrap()).collect())
            .collect();
        assert_eq!(rows.len(), 5);
        for (i, r) in rows.iter().enumerate() {
            let z = -1.0 + 0.5 * i as f64;
            assert_eq!(r[0], i as f64, "{r:?}");
            assert!((r[1] - 0.1 * i as f64).abs() < 1e-9, "{r:?}");
            assert!((r[2] - (50.0 + z)).abs() <= 0.005, "frame {i}: {r:?}");
            assert!((r[3] - (r[2] - 50.0)).abs() < 1e-9, "frame {i}: {r:?}");
        }
        // Without the CSV the file has no times (a z-stack): 1 s apart is assumed.
        assert_eq!(frames[4].timestamp_s, 4.0);
        // With it, each frame gets its time and ground truth back.
        let sidecar = Sidecar::read(Sidecar::beside(&out).expect("stack.csv")).unwrap();
        let frames = TiffStack::open(&out)
            .unwrap()
            .with_sidecar(sidecar)
            .read_all()
            .unwrap();
        assert_eq!(frames[3].timestamp_s, 0.3);
        assert!(frames[3].notes.is_empty());
        let truth = frames[3].truth.unwrap();
        assert_eq!(
            (truth.defocus_um, truth.stage_z_um),
            (rows[3][3], Some(rows[3][2]))
        );
        // Same seed, same bytes.
        let again = dir.join("again.tif");
        let o = zfocus(&[
            "sim",
            "stack",
            "--scene",
            "platform-a",
            "--z-from-um",
            "-1",
            "--z-to-um",
            "1",
            "--step-um",
            "0.5",
            "--seed",
            "1",
            "--out",
            again.to_str().unwrap(),
        ]);
        assert!(o.status.success());
        assert_eq!(std::fs::read(&out).unwrap(), std::fs::read(&again).unwrap());
    }

    #[test]
    fn sim_dataset_labels_every_image_within_its_class() {
        let dir = scratch("cli-dataset");
        let out = dir.join("data");
        let o = zfocus(&[
            "sim",
            "dataset",
            "--scene",
            "robot-a",
            "--from-um",
            "-1",
            "--to-um",
            "1",
            "--spacing-um",
            "1",
            "--per-class",
            "2",
            "--seed",
            "7",
            "--out",
            out.to_str().unwrap(),
            "--json",
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        assert_eq!(one_json_object(&o)["frames"], 6);
        let csv = std::fs::read_to_string(out.join("labels.csv")).unwrap();
        let mut lines = csv.lines();
        assert_eq!(
            lines.next(),
            Some("file,class,class_center_um,defocus_um,pitch_deg,roll_deg,yaw_deg")
        );
        let rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
        assert_eq!(rows.len(), 6);
        for r in &rows {
            assert!(out.join(r[0]).is_file(), "{}", r[0]);
            let center: f64 = r[2].parse().unwrap();
            let d: f64 = r[3].parse().unwrap();
            assert!(d >= center - 0.5 && d < center + 0.5, "{r:?}");
            let pitch: f64 = r[4].parse().unwrap();
            assert!(pitch.abs() <= 20.0);
        }
        assert_eq!(rows[0][0], "c00_0000.png");
        assert_eq!(rows[5][0], "c02_0001.png");
        assert_eq!(rows[5][1], "2");
        // Read back as a folder with its labels: natural order, truth attached.
        let sidecar = Sidecar::read(Sidecar::beside(&out).expect("labels.csv")).unwrap();
        let frames = ImageFolder::open(&out)
            .unwrap()
            .with_sidecar(sidecar)
            .read_all()
            .unwrap();
        assert_eq!(frames.len(), 6);
        for (f, r) in frames.iter().zip(&rows) {
            let t = f.truth.expect("labelled");
            assert_eq!(t.defocus_um, r[3].parse::<f64>().unwrap());
            assert_eq!(t.pose.unwrap().pitch_deg, r[4].parse::<f64>().unwrap());
        }
    }

    #[test]
    fn sim_video_holds_the_rigs_piezo_and_moves_the_object() {
        // Issue 3: the video's stage is the simulated rig's piezo, held at the focal
        // plane (50 um) + --stage-z-um; stage_z_um is its true position.
        let dir = scratch("cli-video");
        let out = dir.join("video.tif");
        let o = zfocus(&[
            "sim",
            "video",
            "--scene",
            "platform-a",
            "--trajectory",
            "sine",
            "--amplitude-um",
            "1",
            "--period-s",
            "0.2",
            "--stage-z-um",
            "0.3",
            "--fps",
            "20",
            "--duration-s",
            "0.2",
            "--out",
            out.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let csv = std::fs::read_to_string(dir.join("video.csv")).unwrap();
        let mut lines = csv.lines();
        assert_eq!(
            lines.next(),
            Some("frame,time_s,object_z_um,stage_z_um,defocus_um")
        );
        let rows: Vec<Vec<f64>> = lines
            .map(|l| l.split(',').map(|v| v.parse().unwrap()).collect())
            .collect();
        assert_eq!(rows.len(), 4);
        for (i, r) in rows.iter().enumerate() {
            let t = 0.05 * i as f64;
            let object = (2.0 * std::f64::consts::PI * t / 0.2).sin();
            assert!((r[1] - t).abs() < 1e-9, "{r:?}");
            assert!((r[2] - object).abs() < 1e-4, "frame {i}: {r:?}");
            assert!((r[3] - 50.3).abs() <= 0.005, "frame {i}: {r:?}");
            assert!(
                (r[4] - (r[2] + r[3] - 50.0)).abs() < 1e-4,
                "frame {i}: {r:?}"
            );
        }
        assert_eq!(TiffStack::open(&out).unwrap().read_all().unwrap().len(), 4);
    }

    #[test]
    fn sim_dataset_varies_the_pipettes_angle_and_position() {
        // Issue 3: a pipette data set must not be one image with noise; each image draws
        // an in-plane angle and a shift, and labels.csv records them.
        let dir = scratch("cli-dataset-pipette");
        let out = dir.join("data");
        let o = zfocus(&[
            "sim",
            "dataset",
            "--scene",
            "pipette",
            "--from-um",
            "-30",
            "--to-um",
            "30",
            "--spacing-um",
            "60",
            "--per-class",
            "2",
            "--seed",
            "7",
            "--out",
            out.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let csv = std::fs::read_to_string(out.join("labels.csv")).unwrap();
        let mut lines = csv.lines();
        assert_eq!(
            lines.next(),
            Some("file,class,class_center_um,defocus_um,yaw_deg,tip_x_um,tip_y_um")
        );
        let rows: Vec<Vec<f64>> = lines
            .map(|l| l.split(',').skip(3).map(|v| v.parse().unwrap()).collect())
            .collect();
        assert_eq!(rows.len(), 4);
        // The default pipette: yaw 0, tip at (-300, 0) um; +-4 degrees, +-20 px of 1.625 um.
        for r in &rows {
            assert!(r[1].abs() <= 4.0, "{r:?}");
            assert!((r[2] + 300.0).abs() <= 32.5 && r[3].abs() <= 32.5, "{r:?}");
        }
        for (i, a) in rows.iter().enumerate() {
            for b in &rows[i + 1..] {
                assert_ne!(a[1..], b[1..], "two images share a pose");
            }
        }
        // The images show it: the pipette's tip moves with the label. The darkest column
        // of the mean over rows is the tip's dark core's, near the labelled tip.
        for (n, r) in rows.iter().enumerate() {
            let file = out.join(format!("c{:02}_{:04}.png", n / 2, n % 2));
            let img = image::open(&file).expect("a PNG").to_luma8();
            let (w, h) = img.dimensions();
            let row_y = (f64::from(h) / 2.0 + r[3] / 1.625).round() as u32;
            let tip_col = f64::from(w) / 2.0 + r[2] / 1.625;
            // Along the pipette's row, the frame left of the tip is background and the
            // body starts at the tip: the first column well below the background.
            let line: Vec<f64> = (0..w)
                .map(|x| {
                    (row_y - 2..=row_y + 2)
                        .map(|y| f64::from(img.get_pixel(x, y).0[0]))
                        .sum::<f64>()
                        / 5.0
                })
                .collect();
            let background = line[..100].iter().sum::<f64>() / 100.0;
            let first = line.iter().position(|&v| v < background - 20.0).unwrap() as f64;
            assert!(
                (first - tip_col).abs() < 15.0,
                "image {n}: {first} vs {tip_col}"
            );
        }
    }

    #[test]
    fn sim_errors_name_the_flag() {
        let o = zfocus(&[
            "sim",
            "frame",
            "--scene",
            "platform-z",
            "--defocus-um",
            "0",
            "--out",
            "f.png",
        ]);
        assert_eq!(o.status.code(), Some(2));
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            err.contains("platform-a, platform-b, robot-a, robot-b, pipette"),
            "{err}"
        );

        let o = zfocus(&[
            "sim",
            "stack",
            "--scene",
            "platform-a",
            "--z-from-um",
            "1",
            "--z-to-um",
            "-1",
            "--step-um",
            "0.1",
            "--out",
            "s.tif",
            "--json",
        ]);
        assert_eq!(o.status.code(), Some(2));
        assert_eq!(
            one_json_object(&o)["error"],
            "--z-from-um (1) must be below --z-to-um (-1)"
        );

        let o = zfocus(&["sim", "stack", "--help"]);
        assert!(o.status.success());
        let help = String::from_utf8_lossy(&o.stdout);
        for needle in [
            "--z-from-um <UM>",
            "--step-um <UM>",
            "[default: 10]",
            "stage_z_um",
            "um",
        ] {
            assert!(
                help.contains(needle),
                "stack --help lacks {needle:?}:\n{help}"
            );
        }
    }
}
