//! A frame made into a network input, exactly as the model card says (and as
//! `models/train/common.py`'s `preprocess` does in training):
//!
//! 1. the frame as 8-bit gray values (frames deeper than 8 bits are scaled by
//!    `255 / max_value`);
//! 2. the central `crop` (top-left at `((H0 - ch) / 2, (W0 - cw) / 2)`, integer
//!    division);
//! 3. the plain mean of each non-overlapping `block x block` block;
//! 4. paper 1, eq. (12): `p'(x, y) = [p(x, y) - sum p / (h w)] / 128` (the paper's 2500
//!    is its 50 x 50 input).

use crate::frames::{Frame, Pixels};

use super::card::InputSpec;
use super::CnnError;

/// Writes the network input of `frame` into `out` (`spec.height * spec.width` values,
/// row-major).
pub fn preprocess_into(frame: &Frame, spec: &InputSpec, out: &mut [f32]) -> Result<(), CnnError> {
    let [ch, cw] = spec.crop;
    let (w0, h0) = (frame.width_px as usize, frame.height_px as usize);
    if w0 < cw || h0 < ch {
        return Err(CnnError::FrameTooSmall {
            frame: [h0, w0],
            crop: spec.crop,
        });
    }
    let (h, w, b) = (spec.height, spec.width, spec.block);
    debug_assert_eq!(out.len(), h * w);
    let (top, left) = ((h0 - ch) / 2, (w0 - cw) / 2);
    let scale = match &frame.pixels {
        Pixels::Gray8(_) => 1.0,
        Pixels::Gray16(_) => 255.0 / f64::from(frame.max_value().max(1)),
    };
    let mut blocks = vec![0.0f64; h * w];
    match &frame.pixels {
        Pixels::Gray8(p) => accumulate(p, w0, top, left, b, w, &mut blocks, f64::from),
        Pixels::Gray16(p) => accumulate(p, w0, top, left, b, w, &mut blocks, f64::from),
    }
    let per_block = scale / (b * b) as f64;
    let mean = blocks.iter().sum::<f64>() * per_block / (h * w) as f64;
    for (o, s) in out.iter_mut().zip(&blocks) {
        *o = ((s * per_block - mean) / 128.0) as f32;
    }
    Ok(())
}

/// Sums each `b x b` block of the crop at (`top`, `left`) into `blocks` (`w` per row).
#[allow(clippy::too_many_arguments)]
fn accumulate<T: Copy>(
    pixels: &[T],
    stride: usize,
    top: usize,
    left: usize,
    b: usize,
    w: usize,
    blocks: &mut [f64],
    value: impl Fn(T) -> f64,
) {
    let h = blocks.len() / w;
    for by in 0..h {
        let row_blocks = &mut blocks[by * w..(by + 1) * w];
        for dy in 0..b {
            let y = top + by * b + dy;
            let row = &pixels[y * stride + left..y * stride + left + w * b];
            for (acc, chunk) in row_blocks.iter_mut().zip(row.chunks_exact(b)) {
                *acc += chunk.iter().map(|&v| value(v)).sum::<f64>();
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(crop: [usize; 2], block: usize) -> InputSpec {
        InputSpec {
            name: "input".into(),
            channels: 1,
            height: crop[0] / block,
            width: crop[1] / block,
            frame: None,
            crop,
            block,
            normalise: "eq12".into(),
        }
    }

    fn frame(w: u32, h: u32, pixels: Pixels, bits: u8) -> Frame {
        Frame {
            index: 0,
            timestamp_s: 0.0,
            width_px: w,
            height_px: h,
            bit_depth: bits,
            pixels,
            truth: None,
            notes: Vec::new(),
        }
    }

    #[test]
    fn blocks_are_averaged_centred_and_normalised_by_eq_12() {
        // 6 x 5 frame, value = 10 * row + col; crop 4 x 4 from (top 1, left 0)... the
        // crop's offsets are ((5 - 4) / 2, (6 - 4) / 2) = (0, 1).
        let (w, h) = (6u32, 5u32);
        let px: Vec<u8> = (0..h)
            .flat_map(|y| (0..w).map(move |x| (10 * y + x) as u8))
            .collect();
        let f = frame(w, h, Pixels::Gray8(px), 8);
        let s = spec([4, 4], 2);
        let mut out = vec![0.0; 4];
        preprocess_into(&f, &s, &mut out).unwrap();
        // Block means: rows 0-1, cols 1-2 -> (1 + 2 + 11 + 12) / 4 = 6.5; then 8.5, 26.5, 28.5.
        let means = [6.5, 8.5, 26.5, 28.5];
        let m = means.iter().sum::<f64>() / 4.0;
        for (o, v) in out.iter().zip(means) {
            assert!((f64::from(*o) - (v - m) / 128.0).abs() < 1e-7, "{out:?}");
        }
    }

    #[test]
    fn sixteen_bit_frames_are_scaled_to_eight_bit_values() {
        let a = frame(2, 2, Pixels::Gray8(vec![0, 255, 255, 0]), 8);
        let b = frame(2, 2, Pixels::Gray16(vec![0, 4095, 4095, 0]), 12);
        let s = spec([2, 2], 1);
        let (mut oa, mut ob) = (vec![0.0; 4], vec![0.0; 4]);
        preprocess_into(&a, &s, &mut oa).unwrap();
        preprocess_into(&b, &s, &mut ob).unwrap();
        assert_eq!(oa, ob);
        assert!((oa[1] - 127.5 / 128.0).abs() < 1e-6);
    }

    #[test]
    fn a_frame_smaller_than_the_crop_is_an_error() {
        let f = frame(4, 4, Pixels::Gray8(vec![0; 16]), 8);
        let e = preprocess_into(&f, &spec([8, 8], 2), &mut [0.0; 16]).unwrap_err();
        assert!(e.to_string().contains("8 x 8"), "{e}");
    }
}
