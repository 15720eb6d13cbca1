//! The 8-bit row pass written for AVX2 with explicit intrinsics (`pulp`'s safe
//! wrappers; the crate stays `forbid(unsafe_code)`): the same sums as
//! [`super::row_pass_u8_inline`], bit for bit, in about half the instructions.
//!
//! The row is taken in blocks of [`BLOCK`] centres. Two unaligned 32-byte
//! loads per row and block, at `x0 - 1` and `x0 + 1`, read as 16-bit words,
//! split with a mask and a shift into the left, centre and right neighbours of
//! the block's even centres (`x0 + 2k`) and of its odd centres (`x0 + 2k + 1`),
//! sixteen `i16` lanes each: no byte shuffles. Every sum is over all centres, so
//! the lane order does not matter. Each new row `y` gives its horizontal terms
//! (`S`, `D`, the centre `I` and `h = 2I - I(x-1) - I(x+1)`, kept in a ring of
//! three rows), its Brenner and Vollath terms and its histogram counts (scalar,
//! in the same loop, so that the scalar increments overlap the vector
//! arithmetic); then centre row `y - 1` takes `Gx`, `Gy`, `v` and `L` from the
//! ring. A last block that does not fit is taken ending at `W - 2`, with a lane
//! mask zeroing the centres the blocks before it already counted.

use core::arch::x86_64::__m256i;

use pulp::x86::V3;

use super::{Histogram, Sums};
use crate::vision::image::Rows;

/// Centres per block: two vectors of sixteen `i16` lanes.
pub(super) const BLOCK: usize = 32;

/// Blocks between spills of the `i32` lanes into `i64`: per block a lane of
/// the Tenengrad accumulator grows by at most `2 * 2 * (2 * 1020^2)` (two
/// `pmaddwd` pairs of two squares, two lane sets), so 256 blocks stay below
/// `2^31`; the other `i32` sums grow less.
const SPILL: u32 = 256;

/// Blocks between widenings of the `i16` modified-Laplacian lanes: per block
/// at most `2 * (510 + 510)`, so 16 blocks stay below `2^15`.
const WIDEN: u32 = 16;

/// The AVX2 row pass; `W >= BLOCK + 2`, `H >= 3`.
pub(super) fn row_pass_u8(simd: V3, rows: &Rows<u8>) -> Sums {
    pulp::Simd::vectorize(simd, Op { simd, rows })
}

struct Op<'r, 'a> {
    simd: V3,
    rows: &'r Rows<'a, u8>,
}

impl pulp::WithSimd for Op<'_, '_> {
    type Output = Sums;

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _simd: S) -> Sums {
        pass(K(self.simd), self.rows)
    }
}

/// The handful of AVX2 operations the pass uses, on `__m256i`.
#[derive(Clone, Copy)]
struct K(V3);

impl K {
    #[inline(always)]
    fn add(self, a: __m256i, b: __m256i) -> __m256i {
        self.0.avx2._mm256_add_epi16(a, b)
    }
    #[inline(always)]
    fn sub(self, a: __m256i, b: __m256i) -> __m256i {
        self.0.avx2._mm256_sub_epi16(a, b)
    }
    #[inline(always)]
    fn abs(self, a: __m256i) -> __m256i {
        self.0.avx2._mm256_abs_epi16(a)
    }
    #[inline(always)]
    fn and(self, a: __m256i, b: __m256i) -> __m256i {
        self.0.avx2._mm256_and_si256(a, b)
    }
    /// `a[2i] b[2i] + a[2i+1] b[2i+1]` as `i32` lanes (`pmaddwd`).
    #[inline(always)]
    fn madd(self, a: __m256i, b: __m256i) -> __m256i {
        self.0.avx2._mm256_madd_epi16(a, b)
    }
    #[inline(always)]
    fn add32(self, a: __m256i, b: __m256i) -> __m256i {
        self.0.avx2._mm256_add_epi32(a, b)
    }
    #[inline(always)]
    fn high_bytes(self, a: __m256i) -> __m256i {
        self.0.avx2._mm256_srli_epi16::<8>(a)
    }
    #[inline(always)]
    fn splat(self, v: i16) -> __m256i {
        self.0.avx._mm256_set1_epi16(v)
    }
    #[inline(always)]
    fn zero(self) -> __m256i {
        self.0.avx._mm256_setzero_si256()
    }
}

/// 32 bytes from `bytes[at..]` as one vector.
#[inline(always)]
fn load(bytes: &[u8], at: usize) -> __m256i {
    let a: [u8; 32] = bytes[at..at + 32].try_into().unwrap();
    pulp::cast(a)
}

/// A row's horizontal terms at one block, per lane set (even centres, odd
/// centres): `S`, `D`, `I`, `h`.
type Slot = [[__m256i; 4]; 2];

/// The vector accumulators (`i32` lanes, but `ml16`: `i16`), and the exact
/// totals they spill into.
struct Acc {
    brenner: __m256i,
    vollath: __m256i,
    lap_sq: __m256i,
    teng: __m256i,
    ml16: __m256i,
    ml32: __m256i,
    /// Blocks since the last widening of `ml16`.
    pending: u32,
    /// Blocks since the last spill.
    blocks: u32,
    totals: [i64; 5],
}

impl Acc {
    #[inline(always)]
    fn new(k: K) -> Self {
        Acc {
            brenner: k.zero(),
            vollath: k.zero(),
            lap_sq: k.zero(),
            teng: k.zero(),
            ml16: k.zero(),
            ml32: k.zero(),
            pending: 0,
            blocks: 0,
            totals: [0; 5],
        }
    }

    /// Before `n <= WIDEN` blocks: widen or spill first if the lanes could
    /// overflow in them (the checks stay out of the block loop).
    #[inline(always)]
    fn make_room(&mut self, k: K, n: u32) {
        if self.pending + n > WIDEN {
            self.widen(k);
        }
        if self.blocks + n > SPILL {
            self.spill(k);
        }
        self.pending += n;
        self.blocks += n;
    }

    #[inline(always)]
    fn widen(&mut self, k: K) {
        // Lanes are at most 32640: signed i16 pairs summed into i32.
        self.ml32 = k.add32(self.ml32, k.madd(self.ml16, k.splat(1)));
        self.ml16 = k.zero();
        self.pending = 0;
    }

    #[inline(always)]
    fn spill(&mut self, k: K) {
        self.widen(k);
        let lanes = [
            &mut self.brenner,
            &mut self.vollath,
            &mut self.lap_sq,
            &mut self.teng,
            &mut self.ml32,
        ];
        for (total, lane) in self.totals.iter_mut().zip(lanes) {
            let v: [i32; 8] = pulp::cast(*lane);
            *total += v.iter().map(|&x| i64::from(x)).sum::<i64>();
            *lane = k.zero();
        }
        self.blocks = 0;
    }
}

#[inline(always)]
fn pass(k: K, rows: &Rows<u8>) -> Sums {
    let (w, h) = (rows.width, rows.height);
    let n = w - 2;
    let full = n / BLOCK;
    // A last, overlapping block ending at centre W - 2, if the blocks leave
    // centres over; its own ring slot (its lanes are other centres).
    let tail = n % BLOCK != 0;
    let slots = full + usize::from(tail);
    let done = 1 + full * BLOCK;
    let tail_x0 = w - 1 - BLOCK;
    // Lane masks of the last block: keep centres >= `done`.
    let mask = |parity: usize| -> __m256i {
        let m: [i16; 16] = core::array::from_fn(|i| {
            if tail_x0 + 2 * i + parity >= done {
                -1
            } else {
                0
            }
        });
        pulp::cast(m)
    };
    let masks = [mask(0), mask(1)];

    let zero_slot: Slot = [[k.zero(); 4]; 2];
    // Rows y, y - 1, y - 2.
    let mut ring = [
        vec![zero_slot; slots],
        vec![zero_slot; slots],
        vec![zero_slot; slots],
    ];
    let mut acc = Acc::new(k);
    let mut hist = Histogram::new();
    let mut vollath_ends = 0i64;
    for y in 0..h {
        let row = rows.row(y);
        hist.make_room(w);
        ring.rotate_right(1);
        let [cur, mid, up] = &mut ring;
        if y >= 2 {
            row_blocks::<true>(
                k, row, full, tail, tail_x0, &masks, cur, mid, up, &mut acc, &mut hist,
            );
        } else {
            row_blocks::<false>(
                k, row, full, tail, tail_x0, &masks, cur, mid, up, &mut acc, &mut hist,
            );
        }
        hist.count_u8(&row[..1]);
        hist.count_u8(&row[done..]);
        vollath_ends += i64::from(row[w - 2]) * i64::from(row[w - 1]);
    }
    acc.spill(k);

    let mut s = Sums::new(w, h);
    let [brenner, vollath, lap_sq, teng, modlap] = acc.totals;
    s.brenner = brenner as u128;
    s.vollath = i128::from(vollath + vollath_ends);
    s.lap_sq = lap_sq as u128;
    s.teng = teng as u128;
    s.modlap = modlap as u128;
    s.hist = hist.finish();
    super::moments_from_histogram(&mut s);
    s.lap = super::laplacian_sum(rows);
    s
}

/// One row's blocks: its horizontal terms into `cur`, its Brenner, Vollath
/// and histogram terms; with `CENTRE`, the stencil sums of the row above
/// (`mid`, with `up` above it).
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn row_blocks<const CENTRE: bool>(
    k: K,
    row: &[u8],
    full: usize,
    tail: bool,
    tail_x0: usize,
    masks: &[__m256i; 2],
    cur: &mut [Slot],
    mid: &[Slot],
    up: &[Slot],
    acc: &mut Acc,
    hist: &mut Histogram,
) {
    let (cur_full, cur_tail) = cur.split_at_mut(full);
    let (mid_full, mid_tail) = mid.split_at(full);
    let (up_full, up_tail) = up.split_at(full);
    let groups = cur_full
        .chunks_mut(WIDEN as usize)
        .zip(mid_full.chunks(WIDEN as usize))
        .zip(up_full.chunks(WIDEN as usize));
    // Blocks from x0 = 1, each reading bytes x0 - 1 ..= x0 + 32.
    let mut windows = row[..full * BLOCK + 2].windows(BLOCK + 2).step_by(BLOCK);
    for ((cur, mid), up) in groups {
        acc.make_room(k, cur.len() as u32);
        for (((c, m), u), win) in cur.iter_mut().zip(mid).zip(up).zip(&mut windows) {
            let win: &[u8; BLOCK + 2] = win.try_into().unwrap();
            hist.count_block(win[1..BLOCK + 1].try_into().unwrap());
            block::<CENTRE, false>(k, win, masks, c, m, u, acc);
        }
    }
    if tail {
        acc.make_room(k, 1);
        let win: &[u8; BLOCK + 2] = row[tail_x0 - 1..tail_x0 + BLOCK + 1].try_into().unwrap();
        block::<CENTRE, true>(
            k,
            win,
            masks,
            &mut cur_tail[0],
            &mid_tail[0],
            &up_tail[0],
            acc,
        );
    }
}

/// One block of 32 centres `x0..x0 + 32` from the bytes `x0 - 1 ..= x0 + 32`:
/// see the module doc.
#[inline(always)]
fn block<const CENTRE: bool, const MASK: bool>(
    k: K,
    win: &[u8; BLOCK + 2],
    masks: &[__m256i; 2],
    cur: &mut Slot,
    mid: &Slot,
    up: &Slot,
    acc: &mut Acc,
) {
    let low = k.splat(0xff);
    let a = load(win, 0);
    let b = load(win, 2);
    let (a_lo, a_hi) = (k.and(a, low), k.high_bytes(a));
    let (b_lo, b_hi) = (k.and(b, low), k.high_bytes(b));
    // (left, centre, right) of the even and of the odd centres.
    let sets = [(a_lo, a_hi, b_lo), (a_hi, b_lo, b_hi)];
    for (p, (l, c, r)) in sets.into_iter().enumerate() {
        let keep = |v: __m256i| if MASK { k.and(v, masks[p]) } else { v };
        let lr = k.add(l, r);
        let c2 = k.add(c, c);
        let s = k.add(lr, c2);
        let h = k.sub(c2, lr);
        let d = k.sub(r, l);
        // Brenner: D^2; Vollath F4: I(x-1) (I(x) - I(x+1)).
        acc.brenner = k.add32(acc.brenner, k.madd(keep(d), d));
        acc.vollath = k.add32(acc.vollath, k.madd(l, keep(k.sub(c, r))));
        cur[p] = [s, d, c, h];
        if CENTRE {
            let [su, du, cu, _] = up[p];
            let [_, dm, cm, hm] = mid[p];
            let gx = k.add(k.add(du, d), k.add(dm, dm));
            let gy = k.sub(s, su);
            let v = k.sub(k.add(cm, cm), k.add(cu, c));
            let lap = k.add(hm, v);
            acc.lap_sq = k.add32(acc.lap_sq, k.madd(keep(lap), lap));
            let g2 = k.add32(k.madd(keep(gx), gx), k.madd(keep(gy), gy));
            acc.teng = k.add32(acc.teng, g2);
            acc.ml16 = k.add(acc.ml16, keep(k.add(k.abs(hm), k.abs(v))));
        }
    }
}
