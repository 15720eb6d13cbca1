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
    // Integer sums, exact, so the input is the same to the bit as summing in f64 (every
    // partial sum is an integer below 2^53); streaming each row once into column sums keeps
    // the reduction a memory-bound pass (issue 23: it was 0.7 ms of a 0.9 ms frame).
    let mut blocks = vec![0u64; h * w];
    let crop = Crop {
        stride: w0,
        top,
        left,
        b,
        w,
    };
    match &frame.pixels {
        // 8-bit pixels: `b` rows of at most 255 fit a u16 column sum up to b = 257, and
        // u16 lanes are twice as many per vector as u32 ones.
        Pixels::Gray8(p) if b <= 257 => dispatch::<u8, u16>(p, crop, &mut blocks),
        Pixels::Gray8(p) => dispatch::<u8, u32>(p, crop, &mut blocks),
        Pixels::Gray16(p) => dispatch::<u16, u32>(p, crop, &mut blocks),
    }
    let per_block = scale / (b * b) as f64;
    let total: u64 = blocks.iter().sum();
    let mean = total as f64 * per_block / (h * w) as f64;
    for (o, &s) in out.iter_mut().zip(&blocks) {
        *o = ((s as f64 * per_block - mean) / 128.0) as f32;
    }
    Ok(())
}

/// Where the blocks lie: the frame's row stride, the crop's top-left corner, the block
/// side and the blocks per row.
#[derive(Clone, Copy)]
struct Crop {
    stride: usize,
    top: usize,
    left: usize,
    b: usize,
    w: usize,
}

/// [`block_sums`] compiled for the best vector unit the CPU has (`pulp` checks it at run
/// time; AVX2 here): its column sums then take 16 pixels per instruction instead of
/// baseline x86-64's 8, and the frame is still read once.
fn dispatch<T, A>(pixels: &[T], crop: Crop, blocks: &mut [u64])
where
    T: Copy + Into<A> + Into<u64>,
    A: Copy + Default + std::ops::AddAssign + Into<u64> + Into<u32>,
{
    struct Op<'a, T, A> {
        pixels: &'a [T],
        crop: Crop,
        blocks: &'a mut [u64],
        _sum: std::marker::PhantomData<A>,
    }
    impl<T, A> pulp::WithSimd for Op<'_, T, A>
    where
        T: Copy + Into<A> + Into<u64>,
        A: Copy + Default + std::ops::AddAssign + Into<u64> + Into<u32>,
    {
        type Output = ();
        #[inline(always)]
        fn with_simd<S: pulp::Simd>(self, _simd: S) {
            block_sums::<T, A>(self.pixels, self.crop, self.blocks);
        }
    }
    pulp::Arch::new().dispatch(Op {
        pixels,
        crop,
        blocks,
        _sum: std::marker::PhantomData::<A>,
    });
}

/// Sums each `b x b` block of the crop into `blocks` (`w` per row): each crop row is
/// added into per-column sums of type `A` (the caller picks one that `b` rows of the
/// largest pixel fit: u16 for 8-bit pixels up to b = 257, u32 for 16-bit ones up to
/// b = 65537), and each block row's column sums are then summed `b` at a time, in `u32`
/// where `b` of them fit (every 8-bit block up to b = 4104).
#[inline(always)]
fn block_sums<T, A>(pixels: &[T], crop: Crop, blocks: &mut [u64])
where
    T: Copy + Into<A> + Into<u64>,
    A: Copy + Default + std::ops::AddAssign + Into<u64> + Into<u32>,
{
    let Crop {
        stride,
        top,
        left,
        b,
        w,
    } = crop;
    if b > 65_537 {
        // Column sums that could overflow: sum each block directly.
        for (i, acc) in blocks.iter_mut().enumerate() {
            let (by, bx) = (i / w, i % w);
            *acc = (0..b)
                .map(|dy| {
                    let start = (top + by * b + dy) * stride + left + bx * b;
                    pixels[start..start + b]
                        .iter()
                        .map(|&v| Into::<u64>::into(v))
                        .sum::<u64>()
                })
                .sum();
        }
        return;
    }
    // Whether b column sums of b pixels each fit a u32: the block's largest sum,
    // b^2 (2^bits - 1), below 2^32.
    let bits = 8 * std::mem::size_of::<T>() as u32;
    let small = (b as u64) * (b as u64) * ((1u64 << bits) - 1) <= u64::from(u32::MAX);
    let width = w * b;
    let mut cols = vec![A::default(); width];
    for (by, row_blocks) in blocks.chunks_exact_mut(w).enumerate() {
        cols.fill(A::default());
        for dy in 0..b {
            let start = (top + by * b + dy) * stride + left;
            for (c, &v) in cols.iter_mut().zip(&pixels[start..start + width]) {
                *c += Into::<A>::into(v);
            }
        }
        for (acc, chunk) in row_blocks.iter_mut().zip(cols.chunks_exact(b)) {
            *acc = if small {
                u64::from(chunk.iter().map(|&v| Into::<u32>::into(v)).sum::<u32>())
            } else {
                chunk.iter().map(|&v| Into::<u64>::into(v)).sum()
            };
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

    /// The reduction as it was first written: each block summed in f64, pixel by pixel.
    fn reference(frame: &Frame, spec: &InputSpec) -> Vec<f32> {
        let (w0, h0) = (frame.width_px as usize, frame.height_px as usize);
        let [ch, cw] = spec.crop;
        let (top, left) = ((h0 - ch) / 2, (w0 - cw) / 2);
        let (h, w, b) = (spec.height, spec.width, spec.block);
        let value = |i: usize| match &frame.pixels {
            Pixels::Gray8(p) => f64::from(p[i]),
            Pixels::Gray16(p) => f64::from(p[i]),
        };
        let scale = match &frame.pixels {
            Pixels::Gray8(_) => 1.0,
            Pixels::Gray16(_) => 255.0 / f64::from(frame.max_value().max(1)),
        };
        let mut blocks = vec![0.0f64; h * w];
        for (i, acc) in blocks.iter_mut().enumerate() {
            let (by, bx) = (i / w, i % w);
            for dy in 0..b {
                for dx in 0..b {
                    *acc += value((top + by * b + dy) * w0 + left + bx * b + dx);
                }
            }
        }
        let per_block = scale / (b * b) as f64;
        let mean = blocks.iter().sum::<f64>() * per_block / (h * w) as f64;
        blocks
            .iter()
            .map(|s| ((s * per_block - mean) / 128.0) as f32)
            .collect()
    }

    #[test]
    fn the_streamed_integer_reduction_is_the_f64_one_to_the_bit() {
        let mut rng = crate::rng::SplitMix64::new(23);
        for (w, h, crop, block, deep) in [
            (800u32, 800u32, [800, 800], 8, false),
            (811, 803, [800, 800], 8, true),
            (130, 97, [90, 120], 3, false),
            (64, 64, [64, 64], 64, true),
            // 8-bit blocks too tall for u16 column sums.
            (300, 260, [258, 258], 258, false),
        ] {
            let n = (w * h) as usize;
            let pixels = if deep {
                Pixels::Gray16((0..n).map(|_| (rng.next_u64() % 4096) as u16).collect())
            } else {
                Pixels::Gray8((0..n).map(|_| rng.next_u64() as u8).collect())
            };
            let f = frame(w, h, pixels, if deep { 12 } else { 8 });
            let s = spec(crop, block);
            let mut out = vec![0.0; s.height * s.width];
            preprocess_into(&f, &s, &mut out).unwrap();
            let want = reference(&f, &s);
            assert!(
                out.iter()
                    .zip(&want)
                    .all(|(a, b)| a.to_bits() == b.to_bits()),
                "{w}x{h} crop {crop:?} block {block}"
            );
        }
    }

    #[test]
    fn a_frame_smaller_than_the_crop_is_an_error() {
        let f = frame(4, 4, Pixels::Gray8(vec![0; 16]), 8);
        let e = preprocess_into(&f, &spec([8, 8], 2), &mut [0.0; 16]).unwrap_err();
        assert!(e.to_string().contains("8 x 8"), "{e}");
    }
}
